# The embedded demonstration: the backbone's shipped trained teacher (a small twin trained on synthetic
# scenes; backbones without one use a tiny random-weight configuration) distilled on synthetic scenes at
# the teacher's own resolution (the size below is for backbones without one), in a few minutes on 2 CPU
# cores. The teachers are small, so their sequences are short: routing is forced on (min_tokens 0) to show
# what it keeps, not to be faster.
version: 1  # no backbone key: the demonstration runs with any --backbone
surgery:
  router_hidden: 64
  surrogate_hidden: 64
  dropout: 0.1
  min_tokens: 0
  saliency: relative  # thresholds in multiples of uniform attention: they hold at every view count
  criterion: probe  # heads chosen by the errors measured at 16 exact rows per head
  probe_modes: mean+strided
  probe_rows: 16
data:
  source: synthetic
  views: 8
  num_scenes: 32
  height: 84
  width: 112
  val_samples: 8
  batch_size: 2
distill:
  seed: 67
  checkpoint_every: 20
  keep_checkpoints: 2
  stage1:
    epochs: 4
    lr: 3.0e-3
  stage2:
    epochs: 1
    lr: 3.0e-4
    temperature: 0.5
    target: outputs
export:
  thresholds: calibrate
  exact_fraction: 0.25  # the probe budget and the router's thresholds both
  mean_fraction: 0.5

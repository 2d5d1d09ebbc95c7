# Convert da3: each global head, per input, to the cheapest of mean pooling and the strided mode (exact
# softmax over every 4th patch key) whose error, measured at 16 exact probe rows, is under a budget, else
# exact attention; the budget calibrated on held-out scenes to 25 % exact heads. The router and surrogate
# are distilled as the paper does (appendix: hidden 64, AdamW lr 1e-3, weight decay 1e-4, dropout 0.1, cosine
# schedule, seed 67, 10 epochs), so the paper's criterion runs the same artifact (set_policy(model,
# "saliency"); the whole paper method: --recipe paper). Point data.path at image folders of several scenes.
version: 1
backbone: da3
surgery:
  router_hidden: 64
  surrogate_hidden: 64
  dropout: 0.1
  min_tokens: auto  # below the crossover a routed layer runs exact: measured on the device that runs the artifact
  saliency: relative
  criterion: probe  # heads chosen by measured errors
  probe_modes: mean+strided
  probe_rows: 16
data:
  source: folder
  path: data/scenes
  views: 16
  sampling: random
  height: 504
  width: 504
  val_samples: 8
  batch_size: 1
distill:
  seed: 67
  mixed_precision: auto
  checkpoint_every: 500
  keep_checkpoints: 3
  stage1:
    epochs: 10
    lr: 1.0e-3
    weight_decay: 1.0e-4
  stage2:
    epochs: 1
    lr: 1.0e-4
    temperature: 0.5
    target: outputs
    train_exact_projections: false
export:
  thresholds: calibrate
  exact_fraction: 0.25
  mean_fraction: 0.5

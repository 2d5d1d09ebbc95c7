# Distil vggt as the paper does (appendix: hidden 64, AdamW lr 1e-3, weight decay 1e-4, dropout 0.1,
# cosine schedule, seed 67, 10 epochs), with thresholds in relative units calibrated on held-out scenes to
# 8 % exact heads, so that they hold at every sequence length (the paper's absolute 0.01 / 0.2:
# surgery.saliency=absolute export.thresholds=fixed). Point data.path at image folders of several scenes.
version: 1
backbone: vggt
surgery:
  router_hidden: 64
  surrogate_hidden: 64
  dropout: 0.1
  min_tokens: auto  # below the crossover a routed layer runs exact: measured on the device that runs the artifact
  saliency: relative
data:
  source: folder
  path: data/scenes
  views: 16
  sampling: random
  height: 392
  width: 518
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
  exact_fraction: 0.08
  mean_fraction: 0.5

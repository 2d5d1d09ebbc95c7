# The paper's method as it is written (VGGT-Prime, appendix): hidden sizes 64, dropout 0.1, seed 67, stage 1
# for 10 epochs with AdamW (lr 1e-3, weight decay 1e-4, cosine schedule), stage 2 soft routing over the
# surrogate and exact branches with the routers frozen, mean pooling added at export untrained, and the fixed
# absolute thresholds tau_low = 0.01, tau_high = 0.2 on the router's saliency (the largest weight of one pooled
# query). Every routed layer routes at every length (min_tokens 0). Compare it with the defaults:
# `primeify convert --backbone vggt --recipe paper --data scenes/ --out runs/paper`, then `primeify eval`.
version: 1  # no backbone key: the paper's recipe runs with any --backbone
surgery:
  router_hidden: 64
  surrogate_hidden: 64
  dropout: 0.1
  min_tokens: 0
  saliency: absolute
  criterion: saliency  # the router's saliency decides, at the thresholds
  routing: three
data:
  source: folder
  path: data/scenes
  views: 16
  sampling: random
  val_samples: 8
  batch_size: 1
distill:
  seed: 67
  stage1:
    epochs: 10
    lr: 1.0e-3
    weight_decay: 1.0e-4
  stage2:
    epochs: 1
    lr: 1.0e-4
    mix: surrogate_exact
    train_routers: false
export:
  thresholds: fixed
  tau_low: 0.01
  tau_high: 0.2

# A GPU-sized policy: same recipe as tiny.yaml, wider and deeper.
model:
  d_model: 512
  n_layers: 8
  n_heads: 8
  mlp_ratio: 4
  dropout: 0.1
data:
  cameras: null
  subgoal: true
  reasoning: true
  subgoal_camera: null
  state_feature: observation.state
  action_feature: action
  text_vocab_size: 1024
  state_bins: 256
  max_instruction_tokens: 48
  max_reasoning_tokens: 32
  max_action_tokens: 96
  frame_stride: 1
  holdout: 0.1
train:
  steps: 30000
  batch_size: 64
  lr: 3.0e-4
  min_lr: 3.0e-5
  warmup_steps: 1000
  weight_decay: 0.05
  grad_clip: 1.0
  prefix_mask: true
  seed: 0
  log_every: 50
  checkpoint_every: 1000
decode:
  steps: 24
  refresh_every: 1

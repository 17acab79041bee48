# The default policy: small enough to train on a laptop CPU in minutes, unchanged on a GPU.
model:
  d_model: 128
  n_layers: 4
  n_heads: 4
  mlp_ratio: 4
  dropout: 0.0
data:
  cameras: null              # observation cameras, in order (null: every camera of the dataset)
  subgoal: true              # chain of thought: predict the subgoal image (needs `dvla-data subgoals`)
  reasoning: true            # chain of thought: predict the reasoning text (needs `dvla-data annotate`)
  subgoal_camera: null       # null: the camera `dvla-data subgoals` recorded
  state_feature: observation.state
  action_feature: action
  text_vocab_size: 512
  state_bins: 256
  max_instruction_tokens: 48
  max_reasoning_tokens: 32
  max_action_tokens: 96      # FAST tokens per chunk; longer chunks are cut (counted in the log)
  frame_stride: 1            # every k-th frame of an episode becomes a training sample
  holdout: 0.1               # share of episodes kept out of training, for `dvla eval` (seeded)
train:
  steps: 1000
  batch_size: 8
  lr: 1.0e-3
  min_lr: 1.0e-4
  warmup_steps: 100
  weight_decay: 0.01
  grad_clip: 1.0
  prefix_mask: true          # block-causal attention: the observation never attends to the response
  seed: 0
  log_every: 10
  checkpoint_every: 250
decode:
  steps: 16                  # parallel decoding steps for the whole response block
  refresh_every: 1           # dLLM-Cache-style: response features recomputed every K steps (1: every step, exact)

# The demo's pipeline (`dvla-data demo`): robosuite's three Lift human demos, shipped inside the
# robosuite wheel, through every stage, offline (heuristic labeler).
#   dvla-data run pipelines/robosuite_lift.yaml
name: robosuite_lift
out: ../outputs/demo
stages:
  - regenerate:
      raw: builtin:robosuite-lift   # robosuite/models/assets/demonstrations/lift/demo.hdf5
      resolution: 256
      noop_filter: at-rest
      rest_velocity: 0.001
      settle_steps: 0
      workers: 2
  - subgoals: {chunk: 5, seed: 0}
  - annotate: {labeler: heuristic, segment_seconds: 3.0}
  - fit-fast: {horizon: 5, vocab_size: 2048}

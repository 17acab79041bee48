# The demo's pipeline: robosuite's Lift human demos (shipped in the robosuite wheel).
# `dvla-data demo` runs it today; `dvla-data run` (issue 7) will read this file.
stages:
  - regenerate:
      raw: robosuite:lift   # robosuite/models/assets/demonstrations/lift/demo.hdf5
      resolution: 256
      noop_filter: at-rest
      rest_velocity: 0.001
      settle_steps: 0
      workers: 2

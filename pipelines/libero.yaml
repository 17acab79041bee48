# LIBERO recipe. Only the regenerate stage exists so far; `dvla-data run` (issue 7) will read
# this file with the later stages (subgoals C=5, annotate, fit-fast) appended.
stages:
  - regenerate:
      raw: ../shared/libero/raw/libero_object
      libero_assets: ../shared/libero/assets
      resolution: 256
      noop_filter: openvla
      settle_steps: 10
      workers: 2

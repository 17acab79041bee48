# The LIBERO recipe on the shared LIBERO-Object fixture (paths relative to this file):
#   dvla-data run pipelines/libero.yaml [--executor ray --address auto]
# Keys: schemas/pipeline.schema.json.
name: libero_object
out: ../outputs/libero_object
stages:
  - regenerate:
      raw: ../../shared/libero/raw/libero_object
      libero_assets: ../../shared/libero/assets   # or leave out and set DVLA_LIBERO_ASSETS
      resolution: 256
      noop_filter: openvla
      settle_steps: 10
      workers: 2
  - subgoals: {chunk: 5, seed: 0}
  - annotate: {labeler: heuristic, segment_seconds: 3.0}
  - fit-fast: {horizon: 5, vocab_size: 2048}

# The real-robot recipe: Franka bags/MCAP -> LeRobot, subgoals C=50, reasoning, FAST.
#   dvla-data run pipelines/franka.yaml --out DIR   (edit `paths` to your recordings)
name: franka
stages:
  - ingest:
      paths: [../recordings]               # bag files, rosbag2 folders, MCAP files, or folders of them
      config: franka_ingest.yaml           # topics -> features (schemas/ingest_config.schema.json)
      workers: 2
  - subgoals: {chunk: 50, seed: 0}
  - annotate: {labeler: heuristic, segment_seconds: 3.0}
  - fit-fast: {horizon: 50, vocab_size: 2048}

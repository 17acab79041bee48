# Franka Panda with two external ZED cameras and a RealSense wrist camera, recorded as ROS1 bags,
# rosbag2 folders or MCAP files:
#   dvla-data ingest RECORDINGS... --config pipelines/franka_ingest.yaml --out DIR [--workers N]
# Keys: schemas/ingest_config.schema.json.
fps: 15
resolution: [256, 256]      # height, width
time: header                # or: log (the recorder's receive times)
task: "put the cup on the rack"   # a <recording>.task.txt sidecar or the bag's `task` metadata wins
cameras:
  observation.images.image: {topic: /zed_left/image_raw}
  observation.images.image2: {topic: /zed_right/image_raw/compressed}
  observation.images.wrist_image: {topic: /wrist/color/image_raw}
state:
  topic: /franka/joint_states
  joints: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
gripper: {topic: /franka/gripper/joint_states, joints: [panda_finger_joint1]}   # width = 2 x finger 1
action: null                # or {topic: ..., field: ...}; null derives it from the next state

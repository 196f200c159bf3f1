# Human keypoints (batchik.motion's skeleton names) -> Unitree G1 (g1_29dof_rev_1_0) frames.
# Read by batchik.retargeting.load_mapping; the default mapping of `batchik retarget --robot g1`.
robot: g1
# The human's segments are scaled to the robot's: each mapped keypoint keeps its direction from the
# nearest mapped ancestor, at the robot's distance between the two frames ("segment"), or every
# keypoint is scaled about the floor by the robot's leg length over the human's ("global").
scale: segment
root: {keypoint: pelvis, frame: pelvis}
feet:        # held on the floor while the source foot stands (contact detected from the source)
  - {keypoint: left_ankle, toe: left_toe, frame: left_ankle_roll_link}
  - {keypoint: right_ankle, toe: right_toe, frame: right_ankle_roll_link}
contact: {height: 0.03, speed: 0.25}   # [m] above the clip's floor, [m/s]
foot_tol: {pos: 0.002, rot: 0.02}      # the feet's pose tolerances [m], [rad]
frames:      # position tasks: tolerance [m] and residual weight
  - {keypoint: left_hip, frame: left_hip_pitch_link}          # (scaling only: no task)
  - {keypoint: right_hip, frame: right_hip_pitch_link}
  - {keypoint: left_knee, frame: left_knee_link, pos_tol: 0.15, weight: 0.05}
  - {keypoint: right_knee, frame: right_knee_link, pos_tol: 0.15, weight: 0.05}
  - {keypoint: chest, frame: torso_link, pos_tol: 0.12, weight: 0.1}
  - {keypoint: left_shoulder, frame: left_shoulder_pitch_link}
  - {keypoint: right_shoulder, frame: right_shoulder_pitch_link}
  - {keypoint: left_elbow, frame: left_elbow_link, pos_tol: 0.15, weight: 0.05}
  - {keypoint: right_elbow, frame: right_elbow_link, pos_tol: 0.15, weight: 0.05}
  - {keypoint: left_wrist, frame: left_rubber_hand, pos_tol: 0.03, weight: 0.5}
  - {keypoint: right_wrist, frame: right_rubber_hand, pos_tol: 0.03, weight: 0.5}

# Human keypoints (batchik.motion's skeleton names) -> Unitree G1 (g1_29dof_rev_1_0) frames.
# Read by batchik.retargeting.load_mapping; the default mapping of `batchik retarget --robot g1`.
# Measured on the shipped walk, turn and squat: 100% of the frames within these tolerances inside the
# URDF's velocity limits, no self-collision on the meshes (docs/DESIGN.md, "Retargeting: G1").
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
# The feet's pose tolerances [m], [rad]: 1 mm, tighter than every other task's, because a standing
# foot moves by up to twice it between frames (it is held where it stands, and the solver stops once
# inside the tolerance): on 32 4 s walk/turn/squat variants the feet slid up to 0.9 mm a frame at 2 mm,
# 0.24 mm at 0.5 mm; 0.5 mm lost one clip of 1,000 library walks from its fifth frame on (its feet's
# targets out of reach inside the velocity box), 1 mm none (docs/DESIGN.md, "Retargeting: contacts and
# smoothness").
foot_tol: {pos: 0.001, rot: 0.02}
frames:      # position tasks: tolerance [m] and residual weight
  - {keypoint: left_hip, frame: left_hip_pitch_link}          # (scaling only: no task)
  - {keypoint: right_hip, frame: right_hip_pitch_link}
  - {keypoint: left_knee, frame: left_knee_link, pos_tol: 0.15, weight: 0.05}
  - {keypoint: right_knee, frame: right_knee_link, pos_tol: 0.15, weight: 0.05}
  - {keypoint: chest, frame: torso_link, pos_tol: 0.12, weight: 0.1}
  # The shoulder keypoint is the arm's centre of rotation: *_shoulder_roll_link (the roll joint, which
  # the pitch and yaw axes pass within 1.4 and 0.6 cm of), 4 cm outboard of the pitch joint. Scaled from
  # the pitch joint the arms hung 4 cm inside G1's, the swinging hands in its hip motors (8 / 6 frames of
  # the walk / turn touching).
  - {keypoint: left_shoulder, frame: left_shoulder_roll_link}
  - {keypoint: right_shoulder, frame: right_shoulder_roll_link}
  # The elbows (and the wrists with them) are shifted 3 cm outwards in the clip's heading frame: G1's
  # hip pitch and roll motors reach out to y = 0.165 m, past the middle of a forearm hanging from the
  # shoulder (0.118-0.18 m at the zero configuration), and from the arms' centres alone the hands
  # still passed 3 mm from them on the walk; shifted, they stay 3 cm clear (the wrists' tolerance)
  # on the shipped clips.
  - {keypoint: left_elbow, frame: left_elbow_link, pos_tol: 0.15, weight: 0.05, shift: [0, 0.03, 0]}
  - {keypoint: right_elbow, frame: right_elbow_link, pos_tol: 0.15, weight: 0.05, shift: [0, -0.03, 0]}
  - {keypoint: left_wrist, frame: left_rubber_hand, pos_tol: 0.03, weight: 0.5}
  - {keypoint: right_wrist, frame: right_rubber_hand, pos_tol: 0.03, weight: 0.5}

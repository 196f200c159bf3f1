# Human keypoints (batchik.motion's skeleton names) -> PAL Talos (talos_reduced) frames.
# Read by batchik.retargeting.load_mapping; the default mapping of `batchik retarget --robot talos`.
# Talos's body is not a scaled human's; each choice below is where the two differ (docs/DESIGN.md,
# "Retargeting: Talos"). Measured on the shipped walk, turn and squat: 100% of the frames within these
# tolerances inside the URDF's velocity limits, no self-collision on the meshes.
robot: talos
scale: segment   # see g1.yaml
# The legs' ratio from the mapped leg segments' lengths, not from the pelvis's height at the clip's
# first frame: a walk starts on a bent leg, which that height compares with Talos's straight one,
# and its pelvis then stood as high as its straight legs reach (a swinging foot out of reach).
legs: segments
# The base frame sits 27 cm above the hip joints, a human pelvis keypoint ~7 cm: the point 20 cm
# below it stands for the pelvis, so that the scaled hips (their direction from the pelvis) land on
# Talos's hips, not 14 cm outside them, and the legs' ratio compares like with like.
# A root task holds the base level and facing the clip's heading (the feet's mean), that point
# within 10 cm of the scaled pelvis: the hands and the chest (at the waist joint, 7 cm above the
# base) leave the base's pitch free, and the solver otherwise bent the hips backwards with the base
# tilted 0.76 rad at the bottom of the squat (its hands out of reach).
root: {keypoint: pelvis, frame: base_link, point: [-0.02, 0.0, -0.2], pos_tol: 0.1, rot_tol: 0.25, weight: 0.2}
feet:
  - {keypoint: left_ankle, toe: left_toe, frame: left_sole_link}
  - {keypoint: right_ankle, toe: right_toe, frame: right_sole_link}
contact: {height: 0.03, speed: 0.25}
# The feet's tolerances: 1 mm (a standing foot moves by up to twice it between frames; at 2 mm the
# feet slid up to 0.75 mm a frame, at 0.5 mm 0.24 mm, which lost a G1 library clip), 0.02 rad. See
# docs/DESIGN.md, "Retargeting: contacts and smoothness".
foot_tol: {pos: 0.001, rot: 0.02}
frames:
  - {keypoint: left_hip, frame: leg_left_1_link}
  - {keypoint: right_hip, frame: leg_right_1_link}
  # Talos's thighs are long for its shins: a scaled human knee need not be where its knee can be with
  # the soles held (up to 6 cm off on the shipped clips), so the knees shape the posture (a small
  # weight) and are judged loosely
  - {keypoint: left_knee, frame: leg_left_4_link, pos_tol: 0.25, weight: 0.05}
  - {keypoint: right_knee, frame: leg_right_4_link, pos_tol: 0.25, weight: 0.05}
  - {keypoint: chest, frame: torso_2_link, pos_tol: 0.12, weight: 0.1}
  # The shoulder keypoint is the arm's centre of rotation: arm_*_2_link (where the arm's roll and
  # twist axes meet), 13.6 cm outboard of arm_*_1_link, whose axis is the shoulder's yaw. Scaled
  # from arm_*_1_link the arms hung 9 cm inside Talos's, the grippers in its thighs.
  - {keypoint: left_shoulder, frame: arm_left_2_link}
  - {keypoint: right_shoulder, frame: arm_right_2_link}
  # The elbows and wrists are shifted outwards (in the clip's heading frame, the wrist by its own
  # shift and the elbow's: 10 cm, ~0.19 rad of shoulder roll): Talos's thighs are as wide as its
  # hanging arms, and its grippers touch them at the URDF's zero configuration (0.11 rad of roll
  # clears them at any hip pitch of the walk; 10 cm leaves room for the wrists' 3 cm tolerance).
  - {keypoint: left_elbow, frame: arm_left_4_link, pos_tol: 0.15, weight: 0.05, shift: [0, 0.05, 0]}
  - {keypoint: right_elbow, frame: arm_right_4_link, pos_tol: 0.15, weight: 0.05, shift: [0, -0.05, 0]}
  # The wrist keypoint is the wrist joint: Talos's wrist centre (arm_*_7_link, where the last three
  # axes meet), not the gripper 9 cm beyond it, whose position the slow wrist joints (1.8 rad/s)
  # would then have to track
  - {keypoint: left_wrist, frame: arm_left_7_link, pos_tol: 0.03, weight: 0.5, shift: [0, 0.05, 0]}
  - {keypoint: right_wrist, frame: arm_right_7_link, pos_tol: 0.03, weight: 0.5, shift: [0, -0.05, 0]}

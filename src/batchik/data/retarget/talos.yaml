# Human keypoints (batchik.motion's skeleton names) -> PAL Talos (talos_reduced) frames.
# Read by batchik.retargeting.load_mapping; the default mapping of `batchik retarget --robot talos`.
robot: talos
scale: segment   # see g1.yaml
root: {keypoint: pelvis, frame: base_link}
feet:
  - {keypoint: left_ankle, toe: left_toe, frame: left_sole_link}
  - {keypoint: right_ankle, toe: right_toe, frame: right_sole_link}
contact: {height: 0.03, speed: 0.25}
foot_tol: {pos: 0.002, rot: 0.02}
frames:
  - {keypoint: left_hip, frame: leg_left_1_link}
  - {keypoint: right_hip, frame: leg_right_1_link}
  # Talos's thighs are long for its shins: a scaled human knee sits ~16 cm from where its knee can be
  # with the soles held, so the knees shape the posture (a small weight) and are judged loosely
  - {keypoint: left_knee, frame: leg_left_4_link, pos_tol: 0.25, weight: 0.05}
  - {keypoint: right_knee, frame: leg_right_4_link, pos_tol: 0.25, weight: 0.05}
  - {keypoint: chest, frame: torso_2_link, pos_tol: 0.12, weight: 0.1}
  - {keypoint: left_shoulder, frame: arm_left_1_link}
  - {keypoint: right_shoulder, frame: arm_right_1_link}
  - {keypoint: left_elbow, frame: arm_left_4_link, pos_tol: 0.15, weight: 0.05}
  - {keypoint: right_elbow, frame: arm_right_4_link, pos_tol: 0.15, weight: 0.05}
  - {keypoint: left_wrist, frame: gripper_left_base_link, pos_tol: 0.03, weight: 0.5}
  - {keypoint: right_wrist, frame: gripper_right_base_link, pos_tol: 0.03, weight: 0.5}

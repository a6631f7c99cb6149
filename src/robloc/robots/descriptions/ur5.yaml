# Universal Robots UR5, CB3 series. Kinematics, limits and visual meshes: ROS-Industrial's ur_description,
# as shipped in the PyPI package rtb-data (rtbdata/xacro/ur_description).
name: ur5
display_name: UR5 (CB3)
source:
  python_package: rtbdata        # where the ROS package lives on disk
  ros_package: ur_description    # resolves $(find ur_description) and package:// URIs
  package_dir: xacro/ur_description
  xacro: urdf/ur5_robot.urdf.xacro
base_frame: base                 # UR controller base frame (URDF base_link turned by pi about z)
joints: [shoulder_pan_joint, shoulder_lift_joint, elbow_joint, wrist_1_joint, wrist_2_joint, wrist_3_joint]
keypoints:                       # name: URDF frame whose origin is the keypoint
  - {name: base, frame: base}
  - {name: shoulder_pan, frame: shoulder_link}
  - {name: shoulder_lift, frame: upper_arm_link}
  - {name: elbow, frame: forearm_link}
  - {name: wrist_1, frame: wrist_1_link}
  - {name: wrist_2, frame: wrist_2_link}
  - {name: wrist_3, frame: wrist_3_link}
  - {name: flange, frame: tool0}
tool_frame: tool0                # the flange: where tools are mounted
elbow_joint: elbow_joint         # the keypoints it turns (wrist 1 .. flange) are the distal ones
program: urscript                # its controller's language (calibrate --suggest writes movej moves)
# The pan and the base's yaw are one number to the keypoints (base and shoulder lie on the pan's axis), and the
# flange lies on wrist 3's axis: the fit holds these at 0 without given angles (robloc.fit).
gauge_joints: [shoulder_pan_joint, wrist_3_joint]
fit:                             # every combination: shoulder forwards/backwards, elbow up/down, wrist flips
  start_grid: [[0], [-pi/2 + 0.6, -pi/2 - 0.6], [1.2, -1.2], [-pi/2, pi/2], [pi/2, -pi/2], [0]]
sampling:                        # the range data sets draw joint angles from
  low: [-pi, -pi, -pi, -pi, -pi, -pi]
  high: [pi, 0, pi, pi, pi, pi]  # the shoulder lift kept above the base (the mounting plane)
  redraw_from: elbow_joint       # a blocked sweep keeps the pan and the shoulder and redraws the rest
view_pose: [0.4, -1.1, 1.3, -1.6, -1.57, 0.3]  # an ordinary working pose, every link in view
tripod_distance: {default: [1.5, 2.6], paper: [0.75, 1.3]}  # metres from a fixed camera, per preset
ignore_collision_links: [ee_link]  # ur_description's 1 cm box for Gazebo, not the robot's shape

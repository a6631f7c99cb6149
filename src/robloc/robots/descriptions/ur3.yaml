# Universal Robots UR3, CB3 series. Kinematics, limits and visual meshes: ROS-Industrial's ur_description,
# as shipped in the PyPI package rtb-data (rtbdata/xacro/ur_description).
name: ur3
display_name: UR3 (CB3)
source:
  python_package: rtbdata        # where the ROS package lives on disk
  ros_package: ur_description    # resolves $(find ur_description) and package:// URIs
  package_dir: xacro/ur_description
  xacro: urdf/ur3_robot.urdf.xacro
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

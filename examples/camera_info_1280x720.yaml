# A ROS camera_info for a 1280x720 camera with a 70-degree-wide lens (fx = fy = 922, like a RealSense D435's
# colour camera): `robloc render --intrinsics` and `robloc predict --intrinsics` read this format.
image_width: 1280
image_height: 720
camera_name: example_720p
camera_matrix:
  rows: 3
  cols: 3
  data: [922.0, 0.0, 639.5, 0.0, 922.0, 359.5, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.0, 0.0, 0.0, 0.0, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [922.0, 0.0, 639.5, 0.0, 0.0, 922.0, 359.5, 0.0, 0.0, 0.0, 1.0, 0.0]

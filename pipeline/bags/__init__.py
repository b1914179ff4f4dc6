"""ROS bags in, without ROS: ROS 1 `.bag` and ROS 2 (sqlite3, MCAP) recordings read with the
pure-Python `rosbags` library.

- paths: whether a path is a bag (`is_bag`) and the path rosbags opens (`bag_path`).
- reader: open a bag (errors become one line naming the bag, exit 2), its topics, counts, rates and
  tf frame tree (`summarize`), and a streaming message iterator.
- tf: the tf buffer, `/tf` and `/tf_static` chained between two named frames through any
  intermediate frames, looked up at any stamp with pipeline.associate.interpolate.
- images: sensor_msgs/Image (mono8, mono16, bgr8, rgb8, ...) and CompressedImage to arrays;
  CameraInfo to the project's CameraModel.
- source: what a calibration reads from a bag: the choice of topics and frames (automatic where
  the bag leaves one sensible choice), the robot side (tf or a pose topic) and the camera side
  (frames decoded and detected as they are read, or a camera pose topic of T_cam_board), for
  pipeline.run.inputs.

Frames and units (docs/conventions.md): a tf edge `parent -> child` holds `T_parent_child`;
metres, seconds (header stamps, ns in the bag).  User docs: docs/bags.md.
"""

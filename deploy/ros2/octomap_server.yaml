# octomap_server's parameters file, read unchanged by canopy-ros2:
#   canopy-ros2 --ros-args --params-file deploy/ros2/octomap_server.yaml -r cloud_in:=/points
octomap_server:
  ros__parameters:
    resolution: 0.05
    frame_id: map
    sensor_model:
      max_range: 30.0
      hit: 0.7
      miss: 0.4
      min: 0.12
      max: 0.97
    occupancy_min_z: 0.1
    occupancy_max_z: 2.0
    # octomap_server's, accepted with a warning that it changes nothing here.
    base_frame_id: base_footprint

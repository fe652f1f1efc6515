import os, canopy
from canopy.bags import read_clouds
client = canopy.Client(os.environ.get("CANOPY_ADDRESS", "127.0.0.1:50051"))
client.wait_until_serving(timeout_s=10)
clouds = read_clouds("../shared/data/ouster_os1_128/ros2/bag_mcap")  # poses from /tf at each stamp
acks = client.ingest_frames(cloud.frame() for cloud in clouds)
plan = client.plan(start=(2.0, -4.0, 0.5), goal=(8.0, 4.0, 0.5), robot_radius_m=0.2)
print(len(acks), "clouds,", plan.status.name, plan.positions_m.shape, len(plan.corridor), "boxes")

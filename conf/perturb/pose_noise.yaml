# @package perturb.pose_noise
# Gaussian noise on the measured pose: 0.05 m in x and y, 0.005 rad in heading.
kind: sensor_noise
pose_std_m: 0.05
heading_std_rad: 0.005

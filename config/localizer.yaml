# Default parameters of the bevdiffloc localizer node, generated from PARAMS in bevdiffloc_core/params.py:
# edit the table there, then run  python -m bevdiffloc_core.param_files --write-yaml config/localizer.yaml
# Use:  ros2 run bevdiffloc_ros localizer --ros-args --params-file config/localizer.yaml
#       ros2 launch bevdiffloc_ros localizer.launch.py   (this file, installed)
#       bag_to_poses BAG --out DIR --params-file config/localizer.yaml   (the same poses offline)
# "/**" applies to the node whatever its name or namespace. Floats must be written with a decimal point
# (ROS parameters are typed: `tuple_spacing: 1` would be an integer and is refused). Units: m, rad, s.
/**:
  ros__parameters:
    checkpoint: ""                  # model .pt; "" = the shipped bevdiffloc_core/models/bevdiffloc_small_synth.pt
    input_topic: points             # sensor_msgs/PointCloud2 in (remap with -r points:=/velodyne_points)
    output_topic: pose              # geometry_msgs/PoseWithCovarianceStamped out
    map_frame: map                  # frame_id of the published pose
    base_frame: base_link           # frame whose pose is published (base_to_sensor is relative to it)
    steps: 2                        # DDIM steps per sample, the model alone (2 scored as 10, 5x cheaper)
    num_samples: 8                  # pose samples per scan (pose = densest cluster; covariance and confidence from it)
    model_pose: fused               # the model's own pose: fused (denoiser samples + nearest database entries), denoiser or lookup (database alone)
    query_turns: 4                  # exact 90-degree turns of each scan looked up in the feature database
    database_search: coarse         # coarse (64 principal components, then the 512 best exactly; about 2x faster), exact, or ivf (an inverted file built at start: cells of 512 entries, 8 read a query; for databases of millions of entries)
    tuple_spacing: 0.2              # s between the tuple's 3 frames (past only: t-0.4, t-0.2, t)
    tuple_spacing_frames: 0         # 0 = tuples by stamp; N = by frame index i-2N, i-N, i instead (exact only)
    tuple_tolerance: 0.05           # s a cached scan may be off a wanted stamp
    tuple_fallback_tolerance: 0.1   # s a stand-in may be off when the wanted scan was skipped; 0 = off
    device: cpu                     # torch device: cpu, cuda, cuda:N or mps
    threads: 0                      # most torch CPU threads per stage, 0 = all cores (light stages use 1)
    precision: float32              # float32 or bfloat16 (CPU autocast)
    seed: 0                         # sampler seed per scan; -1 = running generator (fixed: the offline tool's poses)
    min_points: 100                 # scans with fewer finite points are skipped
    max_points: 1000000             # clouds with more points are skipped before decoding
    qos: sensor_data                # input QoS: sensor_data (best effort, what LiDAR drivers publish) or reliable
    base_to_sensor: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # sensor pose in base_frame: x y z (m) roll pitch yaw (rad); zeros = the sensor is base_frame
    confidence_threshold: 0.5       # estimates with lower confidence (or out of the trained area) are flagged
    flag_covariance_scale: 100.0    # covariance factor for flagged (low-confidence / out-of-area) poses
    unknown_variance: 1000000.0     # variance of z, roll, pitch (not estimated)
    publish_initialpose: false      # also publish every pose on initialpose_topic
    initialpose_topic: /initialpose # where the relocalize service publishes (amcl's seed topic)
    relocalize_samples: 32          # samples for the relocalize service (std_srvs/Trigger)
    relocalize_timeout: 5.0         # s the relocalize service waits for the next localised scan
    warmup: true                    # run the model once at start so the first scan is not slow
    pipelined: true                 # encode the next scan while the previous one is denoised (two threads)
    map_process: true               # register against the map in a process of its own, so the model and the registration run on two cores (small_gicp holds Python's lock)
    diagnostics_period: 1.0         # s between /diagnostics messages
    log_period: 10.0                # s between status log lines
    warn_period: 5.0                # s between repeated warnings of one kind
    publish_tf: true                # TF on /tf at each verified pose: map -> odom with odom_topic, else map -> base_frame
    odom_topic: ""                  # nav_msgs/Odometry of odom_frame -> base_frame; '' = none (TF map -> base_frame)
    odom_frame: odom                # the odometry's frame (the child of map_frame on /tf)
    tf_rate: 10.0                   # Hz the last map -> odom is republished between verified poses
    transform_tolerance: 0.1        # s map -> odom is future-dated by (as amcl's)
    odom_max_extrapolation: 0.05    # s past the newest odometry a scan may lie and still update map -> odom (held, not extrapolated further)
    map_cloud_points: 500000        # most map points sent once on map_cloud (transient local) for RViz; 0 = none
    map: ""                         # point map (.map.npz) poses are verified against; "" = the checkpoint's map, none = the model alone
    hypothesis_steps: 4             # DDIM steps per sample when the map checks the model's poses (steps: the model alone)
    tracking: true                  # with a map: track from the last verified pose; false = every tuple on its own
    model_check_period: 1.0         # s between the model's global checks while tracking (0 = every scan)
    model_check_delay: 0.3          # s after a model check's scan at which its answer is applied; the check runs beside the tracking meanwhile (0 = on its own scan, which waits for it)
    registration_threads: 1         # small_gicp threads of a tracking step (scan preparation and registration) and of the model check's registration; 1 = the same poses bit for bit run to run; 2 = faster on scans back to back (bag_to_poses, a 1,638-scan drive: 68.5 -> 57.0 s), not at 20 Hz; the poses within about 1 cm
    tracking_points: -1             # scan voxels a tracking step registers (the inlier test counts them all): -1 = the map's choice (build_map --calibrate tries 1500 against every voxel; 1500 for a map without calibration), 0 = every one (the town's test drives: median error 0.057 -> 0.053 m, a tracking step about twice the time)
    verify_ratio: 0.0               # least share of scan points within 1 m of the map for a verified pose; 0 = the map's calibrated one (0.9 without)
    early_accept_ratio: 0.95        # the global step stops at the first hypothesis with this inlier ratio
    max_hypotheses: 8               # most hypotheses registered per global step
    neighbour_hypotheses: 24        # feature-database neighbours tried as hypotheses (0 = none)
    turn_hypotheses: 24             # neighbours of each 90-degree turn of the scan, yaw turned back (0 = none)
    heading_retry_deg: 30.0         # when none of a global step's hypotheses verifies, the database is asked again with the scan turned by + and - this (and its 90-degree turns), for headings that no training view of the place had, and those places are registered too; 0 = no second round
    registration_covariance_scale: [0.0, 0.0]  # [xy, yaw] factors of the inverse-Hessian covariance; 0 = the map's calibrated ones ([44, 3.1] without)
    registration_covariance_floor: [0.05, 0.0017]  # [xy m, yaw rad] standard deviations added to the registration covariance (the map's voxels' error)
    model_covariance_scale: [0.825, 1.47]  # [xy, yaw] factors of the model pose's spread, fitted on validation drives (tools/model_alone.py --fit)
    model_covariance_floor: [0.654, 0.00073]  # [xy m, yaw rad] standard deviations added to the model pose's covariance, fitted likewise

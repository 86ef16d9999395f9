# Default ROS 2 parameters of the NIS-SLAM nodes (nis-slam-launch, nis_slam.launch.py,
# or `--ros-args --params-file launch_scripts/params.yaml` on any node).
# Every key maps onto a typed config: node settings (nis_slam_ros/node_config.py) and, under
# `slam`, the core SlamConfig (nis_slam_core/config.py; paper defaults unless set here).
# Unknown slam.* keys and wrongly typed values stop a node with a clear error.
/**:
  ros__parameters:
    threads: 0                 # torch / onnxruntime threads; 0 = slam.threads
    nice: 0                    # 0..19 added to the process's nice value (lower CPU priority)
    status_period: 1.0         # s between status messages on topics.status
    log_period: 10.0           # s between progress log lines
    config_file: ""            # optional core config YAML under slam.* (e.g. configs/tum.yaml)
    topics:                    # name, reliability (reliable|best_effort), durability
      color:                   # (volatile|transient_local), depth (keep-last history)
        name: /camera/color/image_raw
        reliability: best_effort
        depth: 5
      depth:
        name: /camera/depth/image_raw   # registered to colour (RealSense: /camera/aligned_depth_to_color/image_raw); 16UC1 mm or 32FC1 m
        reliability: best_effort
        depth: 5
      camera_info:
        name: /camera/color/camera_info
        reliability: best_effort
        depth: 5
    # The live schedule on two cores at 640x480, 30 Hz: tracking keeps pace with the camera
    # (never waiting for mapping), keyframes come at the rate mapping absorbs, segmentation
    # runs on keyframes and fusion views only. `schedule: exact` is the accuracy reference.
    slam:
      threads: 1               # one core per node process: tracking and mapping each get one
      schedule: live
      tracking:
        relocalise_radius: 0.0 # no grid search (seconds per lost frame): the odometry bridges, ORB + PnP re-localises
      mapping:
        keyframe_every: 5      # exact schedule only
        rays: 1024             # per BA iteration: twice the iterations per CPU second
        mesh_voxel_size: 0.02
      live:
        keyframe_translation: 0.08
        keyframe_rotation: 0.15
        keyframe_interval: 2.0
        max_pending_keyframes: 1
        fusion_stride: 15      # a fusion view every 15 tracked frames: segmentation's CPU share
        first_map_iterations: 50
        iterations_per_version: 10
        idle_iterations: 200
        finish_iterations: 50

segmentation_node:
  ros__parameters:
    model: ""                  # .onnx; "" = models/nis_segmenter.onnx of the checkout
    label_map: ""              # "" = <model stem>.labels.yaml beside the model, or its metadata
    queue_size: 2              # images waiting; full: the oldest fusion view goes first (keyframes may fill 2 + 16)
    nice: 5                    # raises the nice value: tracking gets the CPU first

tracking_node:
  ros__parameters:
    use_segmentation: true     # false: no segmentation node, no semantics
    sync_slop: 0.02            # s
    sync_queue_size: 10
    frame_queue_size: 30       # frames waiting for tracking / the first map
    queue_overflow: thin       # full queue: drop every other frame (thin) or the oldest (oldest)
    max_keyframes_ahead: 0     # exact schedule: keyframes the map tracked against may lack; -1 = no limit
    map_wait_timeout: 10.0     # exact schedule: s a frame waits for that map before tracking goes on without it
    join_pose: ""              # "tx ty tz qx qy qz qw": where the first frame in a running or loaded map is tracked from; "" = its newest keyframe
    path_period: 1.0           # s between /nis_slam/path messages
    path_max_length: 10000
    output_root: ""            # save_trajectory writes only inside this folder; "" = $ROS_HOME/nis_slam (~/.ros/nis_slam)

mapping_node:
  ros__parameters:
    keyframe_queue_size: 16    # full: the oldest fusion view goes first (keyframes may fill 16 + live.max_deferred_keyframes)
    nice: 10                   # background work: tracking gets the CPU first when cores are short
    checkpoint_dir: ""         # "" = no checkpoints (nis-slam-launch sets OUT/checkpoints)
    checkpoint_every: 5        # keyframes
    resume: true
    load_map: ""               # a folder save_map wrote: start from its map (localisation in a known map); "" = new map
    mesh_period: 5.0           # s; meshes only while /nis_slam/semantic_mesh(_marker) has subscribers
    mesh_voxel_size: 0.0       # m; 0 = slam.mapping.mesh_voxel_size
    mesh_max_faces: 300000     # published meshes stay within what RViz draws smoothly (coarser grid beyond; saved meshes are full)
    marker_color_by: semantic  # semantic | rgb
    label_map: ""              # class names/colours of meshes; "" = the default model's label map if present
    render_max_pixels: 2073600 # largest width x height a render_view request may ask for (1920x1080)
    output_root: ""            # save_map writes only inside this folder; "" = $ROS_HOME/nis_slam (nis-slam-launch: OUT)

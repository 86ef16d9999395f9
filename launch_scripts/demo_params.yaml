# CPU-light parameters for `make demo` (scripts/demo.py): a 160x120 synthetic sequence played
# at its recorded 30 Hz on the live schedule (as launch_scripts/params.yaml), on a 2-core
# machine in a minute or two. Smaller hash tables, fewer samples and iterations than the paper.
/**:
  ros__parameters:
    threads: 1
    log_period: 10.0
    topics:
      color: {reliability: reliable, depth: 100}
      depth: {reliability: reliable, depth: 100}
      camera_info: {reliability: reliable, depth: 100}
      segmentation: {depth: 600}
    slam:
      seed: 0
      threads: 1
      schedule: live
      live:
        first_map_iterations: 40
        iterations_per_version: 10
        idle_iterations: 150
        finish_iterations: 50
        fusion_stride: 8
      encoding: {log2_hashmap_size: 14, n_levels: 8}
      render: {far: 8.0, n_uniform: 16, n_surface: 8}
      tracking: {iterations: 15, rays: 384, relocalise_radius: 0.0}
      mapping:
        iterations: 15
        first_frame_iterations: 100
        rays: 1024
        rays_per_keyframe: 1024
        keyframe_every: 5
        mesh_voxel_size: 0.05
      semantic: {n_classes: 11}

segmentation_node:
  ros__parameters:
    queue_size: 600

tracking_node:
  ros__parameters:
    use_segmentation: true
    sync_queue_size: 600
    frame_queue_size: 600

mapping_node:
  ros__parameters:
    keyframe_queue_size: 32
    checkpoint_every: 5
    mesh_period: 10.0

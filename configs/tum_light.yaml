# A CPU-light variant of tum.yaml for a quick look on a 2-core machine (use with --config):
# fewer BA iterations per keyframe and for the first frame. The README's TUM fr2/desk mesh
# picture was made with it (see README "Pictures").
mapping:
  iterations: 30
  first_frame_iterations: 200

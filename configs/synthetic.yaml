# The project's synthetic rooms (exact depth, Replica-like): the paper's Replica settings.
tracking:
  iterations: 40
mapping:
  iterations: 100
render:
  far: 8.0

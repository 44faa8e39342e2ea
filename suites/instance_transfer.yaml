# The paper's Fig. S.2: train on the default instances, then evaluate zero-shot on
# held-out object instances, clutter and a new environment, with ground-truth object
# frames and with keypoint frames estimated from the RGB-D camera (dense SIFT).
# The objects are textured in every scene, so that keypoints can see their orientation.
name: instance_transfer
description: >-
  Fig. S.2: PickCube and StackCube, 10 demos; object-frame baseline and MSG flow MCMC, each
  with ground-truth and with SIFT keypoint frames; evaluated on the default scene, a held-out
  object instance, 4 distractors and a new table/lighting.
tasks: [PickCube, StackCube]
demos: [10]
seeds: [0]
methods:
  - {baseline: object_frame, name: object frame}
  - {baseline: object_frame, frame_source: sift, name: object frame (keypoints)}
  - {composer: mcmc, weighting: exponential, name: MSG flow MCMC}
  - {composer: mcmc, weighting: exponential, frame_source: sift, name: MSG flow MCMC (keypoints)}
variations:
  default: {textured: true}
  instance: {textured: true, instance: 1}
  clutter: {textured: true, clutter: 4}
  environment: {textured: true, environment: 1}
perception:
  reference: {textured: true}
  symmetry: C1          # textured cubes: every face looks different
eval:
  episodes: 10

"""Perception for MSG: object frames estimated from the simulated RGB-D camera.

- :mod:`~msgbench.perception.camera`: the camera's placement, on-demand rendering, lifting.
- :mod:`~msgbench.perception.backbones`: dense descriptors (``sift``; ``dino`` in
  :mod:`~msgbench.perception.dino`).
- :mod:`~msgbench.perception.reference`: reference keypoints from a demo's first frame.
- :mod:`~msgbench.perception.match`, :mod:`~msgbench.perception.fit`: matching, and
  Kabsch inside RANSAC.
- :mod:`~msgbench.perception.source`: :class:`KeypointFrameSource`, a rollout FrameSource.
- :mod:`~msgbench.perception.metrics`: ``frame_error`` up to an object's symmetry.

The scenes it is studied in (textured objects, held-out instances, clutter, environment
variants) are the simulator's: :mod:`msgbench.tasks.scene_variants`.

Importing this package imports none of these (nor ManiSkill, OpenCV or timm).
"""

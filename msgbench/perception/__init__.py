"""Perception for MSG: object frames estimated from the simulated RGB-D camera.

- :mod:`~msgbench.perception.camera`: the camera's placement, on-demand rendering, lifting.
- :mod:`~msgbench.perception.backbones`: dense descriptors (``sift``; ``dino`` in
  :mod:`~msgbench.perception.dino`).
- :mod:`~msgbench.perception.reference`: reference keypoints from a demo's first frame.
- :mod:`~msgbench.perception.match`, :mod:`~msgbench.perception.fit`: matching, and
  Kabsch inside RANSAC.
- :mod:`~msgbench.perception.source`: :class:`KeypointFrameSource`, a rollout FrameSource.
- :mod:`~msgbench.perception.metrics`: ``frame_error`` up to an object's symmetry.
- :mod:`~msgbench.perception.textures`, :mod:`~msgbench.perception.scene`: textured
  objects, held-out instances, clutter and environment variants (variation options).

Importing this package imports none of these (nor ManiSkill, OpenCV or timm).
"""

"""Goal masks from the detector service, as an actor uses them.

- ``exchange``: each env's requests and replies (``MaskExchange``; at most one in flight per
  env), the mask a reply gives and what was refused;
- ``client``: the Zenoh side, spreading requests over the live detector replicas (``MaskClient``);
- ``timing``: when envs ask and who waits, by ``actors.mask_sync`` (``MaskTiming``);
- ``carried``: what carrying a reply's box onto later frames shares (``CarriedMasks``), and
  its three ways, by ``actors.mask_tracking``: ``flow`` (optical flow, ``"lk"``), ``pose``
  (with the camera's pose, ``"pose"``) and ``fusion`` (replies as evidence of where the goal
  lies, ``"fused"``).

Nothing here is imported until a run uses the service (``mask_sync != "gt_local"``).
"""

"""``handover view``: a live picture of the rig in the browser (Rerun's web viewer), and MCAP replays.

* :mod:`shared.geoms`: the MuJoCo model's own geoms and the bodies' poses from a ``qpos``
  (no viewer import; :mod:`handover.tools.foxglove` uses it too);
* :mod:`handover.view.draw`: what each rig message becomes in the viewer (entity paths, blueprint);
* :mod:`handover.view.live`: the Zenoh subscriber that feeds it, decimated, dropping what it cannot draw;
* :mod:`handover.view.replay`: a recording (``handover record``, ``handover simulate --out``) into the same view;
* :mod:`handover.view.server`: the viewer's gRPC server and its web build, served from this machine.

``rerun-sdk`` is the optional extra ``[view]``: only :mod:`draw` and :mod:`server` import it.
"""

"""Traces and viewers: Rerun recordings, a viser viewer, and weight-schedule plots.

- :mod:`msgbench.viz.trace`: the per-episode ``.npz`` trace that everything here reads.
- :mod:`msgbench.viz.record`: ``record_episode`` writes an episode's ``.rrd`` and trace.
- :mod:`msgbench.viz.viewer`: ``serve`` a viser app over episode files.
- :mod:`msgbench.viz.schedules`: ``plot_weight_schedules``, the paper's Fig. 6 panels.

Nothing here is imported by ``import msgbench``; Rerun and viser load only when used.
"""

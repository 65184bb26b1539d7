"""gendp_view: live view of a GenDP robot in rerun (no torch).

- :class:`~gendp_view.view_logger.ViewLogger`: protocol messages -> rerun entities.
- :class:`~gendp_view.live.LiveView`: zenoh subscriptions feeding a ViewLogger.
- :func:`~gendp_view.episode.replay_episode`: a stored episode.
- :class:`~gendp_view.rollout.RolloutRecording`: a simulated rollout to ``.rrd``.
"""

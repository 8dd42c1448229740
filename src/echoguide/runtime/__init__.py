"""The real-time runtime: threads, child processes, scheduling and hand-offs around the pure algorithms.

- :mod:`~echoguide.runtime.servo_loop`: :class:`RealtimeServo`, the closed
  loop on the device interfaces (:mod:`echoguide.devices`).
- :mod:`~echoguide.runtime.tracking_loop`: :class:`RealtimeTracking`, both
  trackers on any volume source, no robot.
- :mod:`~echoguide.runtime.workers`: named threads that stop together, the
  tracking workers.
- :mod:`~echoguide.runtime.tracker_process`: the trackers in child
  processes, volumes through shared memory.
- :mod:`~echoguide.runtime.scanner_process`: the simulator rendering in a
  child process.
- :mod:`~echoguide.runtime.simulated`: the simulator as the loop's scanner,
  robot and EKG, and the ground-truth monitor.
- :mod:`~echoguide.runtime.scheduling`: Linux ``SCHED_FIFO`` and nice values.
- :mod:`~echoguide.runtime.slots`: :class:`LatestSlot`, the newest-value hand-off.

Nothing is imported here (``import echoguide.runtime.slots`` loads that
module alone); the simulated-time driver is :mod:`echoguide.pipeline`.
"""

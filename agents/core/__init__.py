"""Pure logic: estimation, reference trajectories, tracking controllers, followers, metrics.

Nothing in this package does I/O, reads a clock or keeps global state: time and state come in, a
command goes out. Every command reaches the wheels through :func:`controllers.to_wheels`, i.e. the
shared :func:`convoy.protocol.robot.saturate_wheels`.
"""

"""What every long-running process shares: the session, stop signals, status, e-stop, flags."""

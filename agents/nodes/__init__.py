"""The long-running processes: sim host, robot agents, serial driver, ground station."""

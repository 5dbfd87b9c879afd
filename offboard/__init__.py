"""offboard: the gain-scheduled LQI (design, schedule, controller), the in-process study and
the MAVLink offboard app. Imports quadmodel, trajectories and mavio; never mock_autopilot."""

"""mock_autopilot: a PX4 stand-in over MAVLink that flies the paper's nonlinear model.

Imports quadmodel and mavio; never offboard (the two meet only over MAVLink).
"""

"""The simulated Franka family (the paper's §4.1 tasks in MuJoCo): scene, differential-IK actions,
env and scripted experts."""

# The real domain is highway-env itself: one world stepped in Python (every scenario, the reference).
name: highway_env

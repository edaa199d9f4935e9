# The real domain is highway-env itself: its worlds stepped in Python one at a time (every scenario, the reference;
# forsim.envs.worlds.HighwayEnvWorlds behind the same env and evaluation loop as world=torch).
name: highway_env

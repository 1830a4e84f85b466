"""mjx_clutter: clutter clearing with TD3 pushes and rule-based grasps in JAX and MuJoCo MJX."""

__version__ = "0.1.0"

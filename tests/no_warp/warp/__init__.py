"""warp-lang as absent, for the suite's subprocesses (tests/conftest.py puts this folder first
on their PYTHONPATH): they run the jax physics, and where warp-lang is installed mujoco.mjx
imports MuJoCo Warp at its own import, about 6.5 s a process on two cores."""

raise ModuleNotFoundError("No module named 'warp'", name="warp")

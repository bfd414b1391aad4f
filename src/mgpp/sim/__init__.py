"""The bimanual benchmark: two Pandas in MuJoCo (robosuite), six cameras, tasks, experts, executor."""

from mgpp.sim.gl import select_gl_backend

select_gl_backend()  # must run before anything imports mujoco

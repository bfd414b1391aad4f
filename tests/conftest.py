from mgpp.sim.gl import select_gl_backend

select_gl_backend()  # EGL, else OSMesa, before any test module imports mujoco

"""The bimanual benchmark: two Pandas in MuJoCo (robosuite), six cameras, tasks, experts, executor."""

import logging

from mgpp.sim.gl import select_gl_backend

select_gl_backend()  # must run before anything imports mujoco

# robosuite warns at every import about optional parts mgpp does not use; keep its other messages.
_IMPORT_NOISE = ("private macro file", "setup_macros.py", "robosuite_models", "mink-based whole-body IK")


def _not_import_noise(record: logging.LogRecord) -> bool:
    return not any(text in record.getMessage() for text in _IMPORT_NOISE)


logging.getLogger("robosuite_logs").addFilter(_not_import_noise)

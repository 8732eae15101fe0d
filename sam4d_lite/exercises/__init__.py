"""The notebooks' exercise checker: grade a student's function against the library's own code.

    from sam4d_lite.exercises import check
    def my_sine_encoding(x, num_feats, temperature=10000.0): ...
    check("sine_encoding", my_sine_encoding)      # prints what passed or what is wrong

Every exercise in ``notebooks/`` asks for a function that the library already has (the answer is
the library: ``sam4d_lite.modeling.umpe.sine_encoding``, ``sam4d_lite.modeling.mcma.align_memory``,
``sam4d_lite.metrics.boundary_f`` ...). ``check`` calls the student's function and the reference on
the same random inputs (the first one small enough to read) and compares the outputs: first
their structure and shapes, then their values to a tolerance. A failure names the first wrong
entry, the input that produced it, the expected and the received numbers, and, when the answer
matches a known mistake (the SAM4D public code's sine-frequency precedence bug, an ego-motion
transform applied inverted, a boundary F without its tolerance ...), says which one.

``check`` never raises for the student's sake: a stub that raises ``NotImplementedError`` prints
``exercise NAME: not done yet`` and a crashing answer prints the error, so a notebook always runs
to its end. It returns a ``CheckResult`` that is truthy when the answer passed.

The registry ``EXERCISES`` maps a name to an ``Exercise``: the reference function, a generator of
random inputs that reaches every rule of the reference, the tolerance and the known mistakes.
``register`` adds one; a name in ``RESERVED`` is checked as "not registered yet" until it is.

Layout: ``checker`` holds the checker itself and the input generators several exercises share;
each ``nbNN_*`` module registers the exercises of notebook NN when it is imported:

- ``nb00_tour``: iou
- ``nb01_scenes``: project, lidar_rays
- ``nb02_lidar_encoder``: kernel_offsets, voxelize, submanifold_conv
- ``nb03_umpe``: sine_encoding, lift
- ``nb04_mcma``: relative_pose, align_memory, ego_sources
- ``nb05_decoder``: model_pixels, mask_points, box_mean
- ``nb06_data_engine``: vote_rate
- ``nb07_training``: focal_loss, dice_loss
- ``nb08_evaluation``: boundary_map, boundary_f
- ``nb09_prototyping``: memory_select
"""

# The topic modules register their exercises when imported, in notebook order.
from . import (  # noqa: F401
    nb00_tour,
    nb01_scenes,
    nb02_lidar_encoder,
    nb03_umpe,
    nb04_mcma,
    nb05_decoder,
    nb06_data_engine,
    nb07_training,
    nb08_evaluation,
    nb09_prototyping,
)
from .checker import EXERCISES, RESERVED, CheckResult, Exercise, check, register

__all__ = ["EXERCISES", "RESERVED", "CheckResult", "Exercise", "check", "register"]

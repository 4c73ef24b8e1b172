"""qpg: speech-driven upper-body gestures by quantized, phase-guided motion matching.

Data flow, one module per stage::

    corpus -> features -> models -> database -> match -> decode -> BVH

The command line (:mod:`qpg_cli.cli`) is a thin layer over the Python API re-exported here.
"""

__version__ = "0.1.0"

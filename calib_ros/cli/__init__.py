"""The ``calib-ros`` command line: one module per verb (``add_arguments`` + ``run``)."""

import os as _os

# The command line and the nodes solve many small dense problems, the offline path with a
# process per core: multi-threaded BLAS only oversubscribes the cores there. Set before
# numpy loads, for these processes only (importing the library leaves BLAS alone); the
# environment wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

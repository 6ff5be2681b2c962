"""One BLAS thread per process for the offline commands (imported by
``joint_calib.calibrate.cli`` first).

``calibrate`` and ``align`` parallelise across logs, one process per log on every core; the
linear algebra inside each is small (at most a 1140 × 1140 Cholesky), where BLAS threads only
contend with each other and with the other processes. Measured on a busy two-core machine: that
Cholesky takes 30 ms single-threaded and over 1 s with two OpenBLAS threads. Set before numpy
loads; an explicit ``OPENBLAS_NUM_THREADS`` / ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` wins.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

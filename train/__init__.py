"""Estimation and training pipelines built on torchspline (run as ``python -m train.<name>``).

This package keeps the pipelines out of the installed library so that ``torchspline`` itself depends only on torch, numpy and
pytorch-kinematics.
"""

import time

# When the package was first imported: before the jobs import torch and torchspline, whose import
# is the bulk of a job's start-up (train.fit_imu reports it as "imports" in its timing).
STARTED = time.perf_counter()

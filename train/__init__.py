"""Estimation and training pipelines built on torchspline (run as ``python -m train.<name>``).

The pipelines themselves arrive with the estimation and learning issues; this package keeps them
out of the installed library so that ``torchspline`` itself depends only on torch, numpy and
pytorch-kinematics.
"""

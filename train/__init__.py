"""Estimation and training pipelines built on torchspline (run as ``python -m train.<name>``).

This package keeps the pipelines out of the installed library so that ``torchspline`` itself depends only on torch, numpy and
pytorch-kinematics.
"""

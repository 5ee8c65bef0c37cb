"""Shared test set-up: keep DDS traffic of a test session on loopback, on its own domain.

A random ``ROS_DOMAIN_ID`` (1..100) per session so that concurrent test runs on one machine do
not see each other's topics (``BUSENERGY_TEST_DOMAIN_ID`` pins it instead, for developers who
run several suites side by side and want them on distinct domains for sure);
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` so nothing leaves the machine. Set before any test
module creates an rclpy context (and inherited by the processes the tests start).
"""
from __future__ import annotations

import os
import random

# One BLAS thread: the 2-core machines run tests side by side, and OpenBLAS's default thread
# pool made the small least-squares fits 10x slower. Set before numpy is imported.
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')


def pytest_configure(config: object) -> None:
    """Pick the session's DDS domain before tests import rclpy contexts."""
    pinned = os.environ.get('BUSENERGY_TEST_DOMAIN_ID')
    domain = int(pinned) if pinned else random.SystemRandom().randint(1, 100)
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

"""busenergy_ros.tools: the command-line tools.

Importing the package sets up the process for them (:func:`busenergy_ros.procenv.tune_process`:
one BLAS thread unless the environment says otherwise, glibc malloc keeping up to 16 MiB).
"""
from busenergy_ros.procenv import tune_process

tune_process()

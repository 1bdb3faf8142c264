"""Running a plan's jobs on this machine or on a SLURM cluster (through submitit).

:mod:`~geomprompt.cluster.options` (``--executor`` and the ``--slurm-*`` / ``--*-per-run``
settings, checked before anything is submitted), :mod:`~geomprompt.cluster.executors` (this
process, ``spawn`` worker processes, submitit's SLURM and local executors) and
:mod:`~geomprompt.cluster.status` (``reproduce --status``).
"""

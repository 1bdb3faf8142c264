"""``--executor`` and the settings of a run on SLURM, shared by ``reproduce`` and ``demo``.

:class:`ClusterConfig` is a base of their config dataclasses (so every field is a flag and a
YAML key); :meth:`ClusterConfig.check_cluster` refuses what SLURM would refuse, as far as that
can be told without a cluster, before anything is submitted; :func:`check_submission` checks
what the chosen executor needs on this machine (submitit, ``sbatch`` and ``srun`` on PATH).
"""

from __future__ import annotations

import math
import re
import shutil
from dataclasses import dataclass
from typing import Any

from geomprompt.config import option

__all__ = ["EXECUTORS", "ClusterConfig", "check_submission", "slurm_minutes"]

#: ``--executor`` values: this machine, submitit's local executor, a SLURM cluster.
EXECUTORS = ("local", "submitit-local", "slurm")

#: SLURM's ``--time`` formats: minutes, minutes:seconds, hours:minutes:seconds, days-hours,
#: days-hours:minutes, days-hours:minutes:seconds.
_TIME = re.compile(
    r"^(?:(?P<m>\d+)(?::(?P<s>\d+))?"
    r"|(?P<h>\d+):(?P<hm>\d+):(?P<hs>\d+)"
    r"|(?P<d>\d+)-(?P<dh>\d+)(?::(?P<dm>\d+)(?::(?P<ds>\d+))?)?)$"
)

#: SLURM's ``--mem`` format: a size with an optional unit (K, M, G or T; megabytes without).
_MEM = re.compile(r"^\d+(\.\d+)?[KMGT]?B?$", re.IGNORECASE)

#: sbatch options the dedicated flags set (``--slurm-extra`` may not set them a second way).
_OWN = {
    "partition": "--slurm-partition", "account": "--slurm-account", "qos": "--slurm-qos",
    "time": "--time-per-run", "mem": "--mem-per-run", "nodes": "--nodes-per-run",
    "gpus-per-node": "--gpus-per-run", "cpus-per-task": "--cpus-per-run",
    "ntasks-per-node": "--gpus-per-run", "output": "the job's folder", "error": "the job's folder",
}  # fmt: skip


def slurm_minutes(text: str) -> int:
    """Minutes of a SLURM ``--time`` value (rounded up): ``90``, ``1:30:00``, ``2-00:00:00``.

    Raises:
        ValueError: not one of SLURM's formats, or zero.
    """
    match = _TIME.match(text.strip())
    if match is None:
        raise ValueError(
            f"--time-per-run {text!r}: expected one of SLURM's time formats, e.g. 90 (minutes), "
            "12:00:00 (hours:minutes:seconds) or 2-00:00:00 (days-hours:minutes:seconds)"
        )
    g = {k: int(v) for k, v in match.groupdict().items() if v is not None}
    seconds = g.get("m", 0) * 60 + g.get("s", 0)
    seconds += g.get("h", 0) * 3600 + g.get("hm", 0) * 60 + g.get("hs", 0)
    seconds += g.get("d", 0) * 86400 + g.get("dh", 0) * 3600 + g.get("dm", 0) * 60
    seconds += g.get("ds", 0)
    if seconds <= 0:
        raise ValueError(f"--time-per-run {text!r}: expected a time above zero")
    return math.ceil(seconds / 60)


def _name(flag: str, value: str | None) -> None:
    """A partition, account or QOS name: ``None`` (SLURM's default) or one word."""
    if value is None:
        return
    if not value.strip() or re.search(r"[\s,;'\"]", value):
        raise ValueError(
            f"{flag} {value!r}: expected a SLURM name (one word, e.g. gpu); leave it out for "
            "the cluster's default"
        )


@dataclass
class ClusterConfig:
    """Where the runs of a plan run: this machine or a SLURM cluster (through submitit)."""

    @classmethod
    def of(cls, cfg: Any) -> ClusterConfig:
        """The cluster settings of a config that has them (``ReproduceConfig``, ``DemoConfig``)."""
        from dataclasses import fields

        return cls(**{f.name: getattr(cfg, f.name) for f in fields(cls)})

    executor: str = option(
        "local",
        "where the runs run: local (this process, or --jobs worker processes), slurm (one "
        "sbatch job per run, through submitit) or submitit-local (submitit's local executor: "
        "the SLURM code path on this machine, to try a plan)",
        choices=EXECUTORS,
    )
    slurm_partition: str | None = option(None, "SLURM partition (none: the cluster's default)")
    slurm_account: str | None = option(None, "SLURM account to charge")
    slurm_qos: str | None = option(None, "SLURM quality of service")
    gpus_per_run: int = option(
        1, "GPUs per node of a training run on SLURM (one task each, DDP); other runs take one"
    )
    nodes_per_run: int = option(1, "nodes per training run on SLURM")
    cpus_per_run: int = option(0, "CPUs per task on SLURM (0: the cluster's default)")
    mem_per_run: str | None = option(
        None, "memory per node on SLURM, in its format (64G, 500M; none: the cluster's default)"
    )
    time_per_run: str = option(
        "24:00:00",
        "time limit of one job on SLURM (its formats: minutes, HH:MM:SS, D-HH:MM:SS); a run "
        "that reaches it is requeued and resumes from its last checkpoint",
    )
    slurm_array_parallelism: int = option(
        64, "runs queued or running on SLURM at once (the others wait here for a free slot)"
    )
    slurm_extra: list[str] = option(
        [],
        "more sbatch options as KEY=VALUE (constraint=a100), repeatable",
        repeatable=True,
        metavar="KEY=VALUE",
    )

    def check_cluster(self) -> None:
        """Refuse what SLURM would refuse (checked without a cluster), for any executor."""
        if self.executor not in EXECUTORS:
            raise ValueError(f"--executor {self.executor!r}: choose one of {', '.join(EXECUTORS)}")
        for flag, value in (
            ("--slurm-partition", self.slurm_partition),
            ("--slurm-account", self.slurm_account),
            ("--slurm-qos", self.slurm_qos),
        ):
            _name(flag, value)
        for flag, value, low in (
            ("--gpus-per-run", self.gpus_per_run, 0),
            ("--nodes-per-run", self.nodes_per_run, 1),
            ("--cpus-per-run", self.cpus_per_run, 0),
            ("--slurm-array-parallelism", self.slurm_array_parallelism, 1),
        ):
            if value < low:
                raise ValueError(f"{flag} {value}: expected a whole number >= {low}")
        if self.mem_per_run is not None and not _MEM.match(self.mem_per_run.strip()):
            raise ValueError(
                f"--mem-per-run {self.mem_per_run!r}: expected a size in SLURM's format, e.g. "
                "64G or 500M (no sign)"
            )
        slurm_minutes(self.time_per_run)
        self.extra_options()

    def extra_options(self) -> dict[str, str]:
        """``--slurm-extra`` as sbatch options (``{"constraint": "a100"}``)."""
        out: dict[str, str] = {}
        for item in self.slurm_extra:
            key, sep, value = item.partition("=")
            key = key.strip().lstrip("-")
            if not sep or not re.fullmatch(r"[a-z][a-z0-9_-]*", key):
                raise ValueError(
                    f"--slurm-extra {item!r}: expected KEY=VALUE with an sbatch option as KEY, "
                    "e.g. constraint=a100"
                )
            if key.replace("_", "-") in _OWN:
                raise ValueError(
                    f"--slurm-extra {item!r}: {key} is set by {_OWN[key.replace('_', '-')]}"
                )
            out[key.replace("-", "_")] = value
        return out

    def slurm_parameters(self) -> dict[str, Any]:
        """The ``SlurmExecutor.update_parameters`` every job of the plan shares."""
        params: dict[str, Any] = {"time": slurm_minutes(self.time_per_run)}
        for key, value in (
            ("partition", self.slurm_partition),
            ("account", self.slurm_account),
            ("qos", self.slurm_qos),
            ("mem", self.mem_per_run),
            ("cpus_per_task", self.cpus_per_run or None),
        ):
            if value is not None:
                params[key] = value.strip() if isinstance(value, str) else value
        extra = self.extra_options()
        if extra:
            params["additional_parameters"] = extra
        return params


def check_submission(executor: str) -> None:
    """What ``executor`` needs on this machine, before anything is submitted: submitit for
    ``slurm`` and ``submitit-local``; ``sbatch`` and ``srun`` on PATH for ``slurm``."""
    if executor == "local":
        return
    from geomprompt.extras import require

    require("submitit", f"--executor {executor}")
    if executor == "slurm":
        missing = [tool for tool in ("sbatch", "srun", "sacct") if shutil.which(tool) is None]
        if missing:
            raise ValueError(
                f"--executor slurm: {', '.join(missing)} not found on PATH; run on a machine "
                "of the SLURM cluster (a login node), or use --executor local"
            )

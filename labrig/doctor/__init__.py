"""``labrig doctor``: check the rig without moving anything, and say what to do.

Diagnostics as data: :mod:`labrig.doctor.gather` collects facts (port listings,
USB descriptors, file permissions, device replies, timings) into a
:class:`~labrig.doctor.facts.RigFacts`; :mod:`labrig.doctor.checks` turns them
into verdicts with pure functions, one per check; this module runs both and
formats the report::

    from rigcore.config import load_rig
    from labrig.doctor import diagnose, format_report

    cfg = load_rig("rig.yaml")
    report = diagnose(cfg, out_dir="sessions/")
    print(format_report(cfg, report.verdicts))
    report.ready            # no check failed

The operator guide (``docs/operator-guide.md``) explains each fix.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from labrig.doctor.checks import CHECKS, STATUSES, Verdict, ready, run_checks
from labrig.doctor.facts import RigFacts, to_plain
from labrig.doctor.gather import gather_facts
from rigcore.config import RigConfig

__all__ = ["CHECKS", "DoctorReport", "RigFacts", "Verdict", "diagnose", "format_report",
           "ready", "run_checks", "to_plain"]


@dataclass(frozen=True)
class DoctorReport:
    """The facts gathered and the verdicts drawn from them."""

    facts: RigFacts
    verdicts: list[Verdict]

    @property
    def ready(self) -> bool:
        return ready(self.verdicts)

    def counts(self) -> dict[str, int]:
        return {s: sum(v.status == s for v in self.verdicts) for s in STATUSES}


def diagnose(cfg: RigConfig, out_dir: str | os.PathLike = ".", **gather_options) -> DoctorReport:
    """Gather the facts of rig ``cfg`` (sessions written to ``out_dir``) and run every check.

    ``gather_options`` go to :func:`labrig.doctor.gather.gather_facts`
    (``window_s``, ``sysfs_root``, ``progress``).
    """
    facts = gather_facts(cfg, out_dir, **gather_options)
    return DoctorReport(facts, run_checks(cfg, facts))


def _devices_line(cfg: RigConfig) -> str:
    parts = []
    for name, section in (("stage", cfg.stage), ("camera", cfg.camera), ("mocap", cfg.mocap)):
        parts.append(f"{name} {section.driver}")
    return ", ".join(parts)


def format_report(cfg: RigConfig, verdicts: list[Verdict], strict: bool = False) -> str:
    """The report as ``labrig doctor`` prints it: one line per check, then what to do."""
    width = max(len(v.check) for v in verdicts) if verdicts else 10
    lines = [f"labrig doctor: rig {cfg.name!r} ({_devices_line(cfg)})", ""]
    for v in verdicts:
        lines.append(f"{v.status:<4}  {v.check:<{width}}  {v.summary}")
        if v.status != "OK":
            for i, part in enumerate(v.hint.splitlines()):
                lead = "-> " if i == 0 else "   "
                lines.append(f"{'':<4}  {'':<{width}}  {lead}{part}")
    n = {s: sum(v.status == s for v in verdicts) for s in STATUSES}
    ok = ready(verdicts, strict)
    verdict = "the rig is ready" if ok else "the rig is NOT ready"
    lines += ["", f"{verdict}: {n['OK']} OK, {n['WARN']} WARN, {n['FAIL']} FAIL"]
    return "\n".join(lines)

"""Fleet-scale jobs: one code path from a laptop to a Ray cluster (issue 13).

    explain_logs       many recorder dumps -> resumable JSON-lines results (`rtvla-edge explain --out`)
    teacher_targets    a frozen teacher run once per distillation sample (`rtvla-edge distill-data --teacher-targets`)
    EngineOptions      where the work runs: `local` (in-process, no Ray) or `ray` (a Ray Data actor pool)

    engine.py          the two engines over one worker class
    logs.py            logs -> content-hashed (log, frame) items
    explainer.py       the explain worker (torch-free)
    results.py         the append-only, resumable results file
    explain_logs.py    the explain job
    teacher_targets.py the teacher-targets job (torch)
    (the commands: rtvla_edge/cli/offline.py `explain`, rtvla_edge/cli/distill.py `distill-data`)
"""

from rtvla_edge.fleet.engine import ENGINES, EngineOptions, run_batches
from rtvla_edge.fleet.explain_logs import FleetSummary, explain_logs
from rtvla_edge.fleet.results import ResultsFile
from rtvla_edge.fleet.teacher_targets import TargetsSummary, teacher_targets

__all__ = ["ENGINES", "EngineOptions", "FleetSummary", "ResultsFile", "TargetsSummary", "explain_logs",
           "run_batches", "teacher_targets"]

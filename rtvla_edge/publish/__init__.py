"""Publishing an output directory without losing anything: a guarded, staged, atomic replacement.

    guard (check_target)  ->  staging()  ->  write into it  ->  swap_in  ->  old removed
                                 |  SIGINT/SIGTERM or an error: staging removed, target untouched
                                 '  a crash: the staging dir names its host and pid, and the next
                                    run removes it (remove_stale)
"""

from rtvla_edge.publish.directory import check_target, remove_stale, staging, swap_in
from rtvla_edge.publish.signals import terminate_as_exit

__all__ = ["check_target", "remove_stale", "staging", "swap_in", "terminate_as_exit"]

"""The planner as it was before issue 19 (commit 1c67455), frozen for `planner_throughput --legacy`.

Only the benchmark imports it: it plans the same queries with the old collision checker, motion planner
and pool so that one invocation gives before/after figures on the same machine. Delete it once the
before/after device figures are recorded.
"""

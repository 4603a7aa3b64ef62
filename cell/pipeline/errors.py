"""Named errors of the pipeline's stages. Their ``code`` strings are part of the MES/pendant API
(the service shell reports them unchanged)."""

from __future__ import annotations

from cell.errors import CellError


class StageError(CellError):
    code = "stage_error"


class UnknownObject(StageError):
    code = "unknown_object"


class JobCancelled(StageError):
    """Raised inside a stage when its job is cancelled, stopped or aborted (internal)."""

    code = "job_cancelled"


class StageFault(StageError):
    """Equipment failure during a stage (robot driver, camera): the cell goes to ``fault``."""

    code = "stage_fault"


class GraspNotForceClosure(StageError):
    """The planned, collision-free grasp fails the collision area's force-closure test
    (``grasp.require_force_closure``): the job fails, the cell stays idle."""

    code = "grasp_not_force_closure"


class PartDropped(StageError):
    """The physics cell's part was not held through the post-grasp motion (not in both fingers,
    on the table, or slipped beyond ``evaluate.slip_max_m`` / ``slip_max_deg``): the job fails,
    its result carries the ``held`` block."""

    code = "part_dropped"

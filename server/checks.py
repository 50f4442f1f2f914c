"""``GET /api/run/checks``: the pre-start checklist, live, from the supervisor's own start checks.

The loop answers with ``Supervisor.start_problems`` (what a Start at the configured speed
would be refused for now); ``core.runtime.start_checks`` sorts them into the named checks
the panel lists. The panel enables Start only when ``ready``, and the supervisor still
decides when Start is pressed.
"""

from __future__ import annotations

from typing import Annotated, Protocol, runtime_checkable

from fastapi import APIRouter, Depends, HTTPException, Request
from starlette.concurrency import run_in_threadpool

from core.runtime.api import Refused
from core.runtime.start_checks import start_checks
from server.api import _errors
from server.auth import Principal
from server.auth import viewer as viewer_dependency
from server.models import StartChecksResponse


@runtime_checkable
class ChecksStartProblems(Protocol):
    """A runtime that can say what a Start would be refused for (``core.runtime.Runtime``)."""

    def start_problems(self) -> list[str]: ...


router = APIRouter(prefix="/api")
Viewer = Annotated[Principal, Depends(viewer_dependency)]


@router.get("/run/checks", response_model=StartChecksResponse, responses=_errors(401, 501), tags=["motion"])
async def run_checks(request: Request, _: Viewer) -> StartChecksResponse:
    """Every start check with its state and why; ``ready`` when a Start would pass them all."""
    runtime = request.app.state.ctx.runtime
    if not isinstance(runtime, ChecksStartProblems):
        raise HTTPException(501, "this runtime cannot report its start checks")
    try:
        problems = await run_in_threadpool(runtime.start_problems)
    except Refused as exc:
        problems = [f"the loop cannot answer: {exc.reason}"]
    gnss_needed = runtime.config.control.active == "path" if hasattr(runtime, "config") else True
    checks = start_checks(problems, gnss_needed=gnss_needed)
    return StartChecksResponse(ready=not problems, checks=checks, problems=problems)

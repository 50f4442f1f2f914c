"""REST routes for Autobike's files: LabVIEW configuration import, trajectory CSVs, past runs and their player.

- ``POST /api/config/import-labview`` (operator, body: the configuration.xml): the config the
  import would give over the current one, the diff, where each field went; nothing saved.
  ``POST /api/config/import-labview/{import_id}/save`` saves it as the next version (409 if
  the config changed since the preview).
- ``POST /api/trajectories?name=FILE.csv`` (operator, body: a trajectorymat CSV): checked
  (422 naming each bad row), stored under a content id, previewed (points, length, speed
  range). ``GET /api/trajectories`` and ``/{id}`` list and preview; ``POST
  /api/trajectories/{id}/select`` makes it the config's trajectory (a new version) for the
  next run, at its Vref.
- ``GET /api/runs``: every run with its outcome. ``POST /api/runs/import?filename=...``
  (operator, body: a zipped LabVIEW run folder or a data CSV, within the server's body
  limit): imported with the current config into a new run. ``POST /api/runs/{name}/replay``
  replays a run with the current config into a new run.
- The player: ``GET /api/runs/{name}/player`` (time span, topics, outcome), ``/series``
  (fields of a topic over time, thinned), ``/frame?t_s=`` (the newest message of each topic
  at a time: what the map, the 3D view and the plots show at the scrub position) and
  ``/track`` (the path and the GNSS fixes).

Bad files get a 422 naming the problem (and the row); nothing is written or changed then.
The CPU-heavy work (the LabVIEW preview, the trajectory check, log import and replay:
``server.autobike_jobs``) runs in a job worker process at normal priority
(``server.jobs.JobPool``, at most two jobs at once: 429 beyond), never on the server's
real-time threads; a job past its time limit is ended (504), a worker that dies is a 500
naming it, and a client that goes away ends its job. Each job writes only into a work
directory the route removes afterwards, so a job that did not answer leaves nothing.
Reading a run for the player and the outcomes still runs on the thread pool.
"""

from __future__ import annotations

import json
import secrets
import shutil
import tempfile
import threading
from collections import OrderedDict
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path, PurePath
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, HTTPException, Query, Request
from fastapi import Path as PathParam
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from core.autobike.errors import AutobikeFileError
from core.autobike.mcap_io import RunFileError
from core.autobike.runs import RunView
from core.autobike.trajectory_file import TrajectoryTable, read_trajectory_csv
from core.autobike.upload import safe_stem
from core.config import ConfigError, ScooterdeckConfig, TableTrajectory, config_to_data, parse_config
from server.api import (
    Ctx,
    LogName,
    Operator,
    ServerContext,
    Viewer,
    _errors,
    client_label,
    config_problems,
    find_log,
    log_file,
    save_and_apply,
)
from server.autobike_jobs import (
    AlreadyImported,
    ImportedLog,
    TrajectoryCheck,
    check_trajectory,
    import_log,
    preview_labview,
    replay_log,
)
from server.autobike_models import (
    FrameResponse,
    ImportResponse,
    LabviewImportPreview,
    NotPlaced,
    Placement,
    PlayerIndex,
    ReplayResponse,
    RunOutcomeModel,
    RunsResponse,
    SeriesResponse,
    TrackResponse,
    TrajectoriesResponse,
    TrajectoryPreview,
    TrajectorySummary,
)
from server.jobs import JobPool, job_responses
from server.models import ConfigSaved

router = APIRouter(prefix="/api")
MAX_PREVIEWS = 8
MAX_VIEWS = 2
TRAJECTORY_ID = r"^[0-9a-f]{16}$"
#: Time limits of the heavy jobs (s): past them the job's worker is killed (504). The panel
#: waits as long, plus the body's transfer (web/lib/files_api.js, from the generated
#: JOB_TIME_LIMITS_S); a script may wait longer, not for ever.
IMPORT_TIMEOUT_S = 300.0
REPLAY_TIMEOUT_S = 300.0
CHECK_TIMEOUT_S = 60.0  # a LabVIEW preview, a trajectory check: seconds for the largest file
JOB_TIME_LIMITS_S = {"import": IMPORT_TIMEOUT_S, "replay": REPLAY_TIMEOUT_S, "check": CHECK_TIMEOUT_S}
JOB_RESPONSES = job_responses()
_previews: OrderedDict[str, tuple[ScooterdeckConfig, int | None]] = OrderedDict()
_views: OrderedDict[tuple[str, int, float], RunView] = OrderedDict()
_views_lock = threading.Lock()


def _body(kind: str, media: list[str]) -> dict[str, Any]:
    return {
        "requestBody": {
            "required": True,
            "description": kind,
            "content": {m: {"schema": {"type": "string", "format": "binary"}} for m in media},
        }
    }


async def _read(request: Request) -> bytes:
    try:
        raw = await request.body()
    except ClientDisconnect:
        raise HTTPException(400, detail="the client went away while sending the body") from None
    if not raw:
        raise HTTPException(422, detail=[{"loc": ["body"], "msg": "the body is empty", "type": "file"}])
    return raw


def _jobs(request: Request) -> JobPool:
    jobs: JobPool = request.app.state.jobs  # made by server.app.create_app, closed with the app
    return jobs


@asynccontextmanager
async def _work_dir(ctx: ServerContext) -> AsyncIterator[Path]:
    """A fresh directory for one job's files, removed afterwards (off the event loop) whatever happened."""
    ctx.settings.data_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".job-", dir=ctx.settings.data_dir))
    try:
        yield tmp
    finally:
        with anyio.CancelScope(shield=True):  # removed even when the request is cancelled (shutdown)
            await run_in_threadpool(shutil.rmtree, tmp, True)


def _file_error(exc: AutobikeFileError) -> HTTPException:
    # the file's own name only: where the server unpacked or staged it is none of the client's business
    source = PurePath(exc.source).name
    return HTTPException(
        422, detail=[{"loc": ["body"], "msg": p, "type": "file", "source": source} for p in exc.problems]
    )


# --------------------------------------------------------------------------- LabVIEW configuration


def _import_base(ctx: ServerContext) -> tuple[ScooterdeckConfig, int | None]:
    with ctx.config_lock:  # a thread-pool call: a config save holds this lock while the loop applies it
        return ctx.runtime.config, ctx.store.latest_version()


@router.post(
    "/config/import-labview",
    response_model=LabviewImportPreview,
    responses=_errors(400, 401, 403, 413, 422) | JOB_RESPONSES,
    tags=["config"],
    openapi_extra=_body("LabVIEW's configuration.xml", ["application/xml", "text/xml", "application/octet-stream"]),
)
async def import_labview_preview(ctx: Ctx, _: Operator, request: Request) -> LabviewImportPreview:
    """Lay a configuration.xml over the current config: the result, the diff and the report. Saves nothing."""
    raw = await _read(request)
    base, version = await run_in_threadpool(_import_base, ctx)
    try:
        result = await _jobs(request).run("the LabVIEW import preview", preview_labview, raw, base,
                                          timeout_s=CHECK_TIMEOUT_S, request=request)
    except AutobikeFileError as exc:
        raise _file_error(exc) from None
    except ConfigError as exc:
        raise HTTPException(422, detail=config_problems(exc)) from None
    import_id = secrets.token_hex(8)
    _previews[import_id] = (result.config, version)
    while len(_previews) > MAX_PREVIEWS:
        _previews.popitem(last=False)
    return LabviewImportPreview(
        import_id=import_id,
        base_version=version,
        document=result.config,
        changes=result.changes,
        placed=[Placement(**p) for p in result.placed],
        not_placed=[NotPlaced(**n) for n in result.not_placed],
        contradictions=result.contradictions,
    )


@router.post(
    "/config/import-labview/{import_id}/save",
    response_model=ConfigSaved,
    responses=_errors(401, 403, 404, 409, 422),
    tags=["config"],
)
def import_labview_save(
    ctx: Ctx, principal: Operator, request: Request,
    import_id: Annotated[str, PathParam(pattern=r"^[0-9a-f]{16}$", description="From the preview")],
) -> ConfigSaved:
    """Save a previewed import as the next config version (409 if the config changed since)."""
    entry = _previews.get(import_id)
    if entry is None:
        raise HTTPException(404, detail=f"no import preview {import_id!r} (preview again)")
    config, base_version = entry
    with ctx.config_lock:
        if ctx.store.latest_version() != base_version:
            raise HTTPException(409, detail="the config changed since the preview; preview the import again")
        saved = save_and_apply(ctx, config, client_label(request, principal), "import-labview configuration.xml")
    _previews.pop(import_id, None)
    return saved


# --------------------------------------------------------------------------- trajectories


def _trajectory_dir(ctx: ServerContext) -> Path:
    return ctx.settings.data_dir / "trajectories"


def _selected_file(ctx: ServerContext) -> str | None:
    shape = ctx.runtime.config.trajectory.shape
    return shape.file if isinstance(shape, TableTrajectory) else None


def _summary(ctx: ServerContext, tid: str, p: dict[str, Any], name: str) -> dict[str, Any]:
    """The listing's fields of a trajectory from its ``TrajectoryTable.preview()`` figures."""
    path = str((_trajectory_dir(ctx) / f"{tid}.csv").resolve())
    return {
        "id": tid, "name": name, "rows": p["rows"], "length_m": p["length_m"],
        "speed_min_m_s": p["speed_min_m_s"], "speed_max_m_s": p["speed_max_m_s"],
        "x_range_m": tuple(p["x_range_m"]), "y_range_m": tuple(p["y_range_m"]),
        "selected": _selected_file(ctx) == path, "warnings": p["warnings"],
    }


def _load_trajectory(ctx: ServerContext, tid: str) -> tuple[TrajectoryTable, str]:
    d = _trajectory_dir(ctx)
    path = d / f"{tid}.csv"
    if not path.is_file():
        raise HTTPException(404, detail=f"no trajectory {tid!r}")
    meta = d / f"{tid}.json"
    name = json.loads(meta.read_text())["name"] if meta.is_file() else f"{tid}.csv"
    return read_trajectory_csv(path), str(name)


def _store_trajectory(ctx: ServerContext, raw: bytes, check: TrajectoryCheck, name: str) -> TrajectoryPreview:
    tid = check.tid
    d = _trajectory_dir(ctx)
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"{tid}.csv"
    if not path.exists():
        tmp = d / f".{tid}.{secrets.token_hex(4)}.partial"
        try:
            tmp.write_bytes(raw)
            (d / f"{tid}.json").write_text(json.dumps({"name": name}))
            tmp.replace(path)
        finally:
            tmp.unlink(missing_ok=True)
    return TrajectoryPreview(**_summary(ctx, tid, check.preview, name), points=check.points)


@router.post(
    "/trajectories",
    response_model=TrajectoryPreview,
    responses=_errors(400, 401, 403, 413, 422) | JOB_RESPONSES,
    tags=["trajectory"],
    openapi_extra=_body("A trajectorymat CSV: X m, Y m, Psi rad, Vref m/s per row", ["text/csv", "text/plain"]),
)
async def upload_trajectory(
    ctx: Ctx, _: Operator, request: Request,
    name: Annotated[str, Query(min_length=1, max_length=200)] = "trajectory.csv",
) -> TrajectoryPreview:
    """Check and store a trajectory CSV; 422 names each bad row. Selecting it is a separate step."""
    raw = await _read(request)
    safe = safe_stem(name, "trajectory") + ".csv"
    try:
        check = await _jobs(request).run("the trajectory check", check_trajectory, raw, safe,
                                         timeout_s=CHECK_TIMEOUT_S, request=request)
    except AutobikeFileError as exc:
        raise _file_error(exc) from None
    return await run_in_threadpool(_store_trajectory, ctx, raw, check, safe)


@router.get("/trajectories", response_model=TrajectoriesResponse, responses=_errors(401), tags=["trajectory"])
def list_trajectories(ctx: Ctx, _: Viewer) -> TrajectoriesResponse:
    """Every stored trajectory file, with its length and speed range."""
    d = _trajectory_dir(ctx)
    out = []
    for path in sorted(d.glob("*.csv")) if d.is_dir() else []:
        if not path.stem.isalnum() or len(path.stem) != 16:
            continue
        try:
            table, name = _load_trajectory(ctx, path.stem)
        except (AutobikeFileError, HTTPException, ValueError):
            continue
        out.append(TrajectorySummary(**_summary(ctx, path.stem, table.preview(), name)))
    return TrajectoriesResponse(trajectories=out)


TrajectoryId = Annotated[str, PathParam(pattern=TRAJECTORY_ID, description="From POST /api/trajectories")]


@router.get("/trajectories/{tid}", response_model=TrajectoryPreview, responses=_errors(401, 404, 422),
            tags=["trajectory"])
def get_trajectory(ctx: Ctx, _: Viewer, tid: TrajectoryId) -> TrajectoryPreview:
    """One stored trajectory with its points, for the map."""
    table, name = _load_trajectory(ctx, tid)
    return TrajectoryPreview(**_summary(ctx, tid, table.preview(), name), points=list(table.points))


@router.post("/trajectories/{tid}/select", response_model=ConfigSaved, responses=_errors(401, 403, 404, 409, 422),
             tags=["trajectory"])
def select_trajectory(ctx: Ctx, principal: Operator, request: Request, tid: TrajectoryId) -> ConfigSaved:
    """Make the file the config's trajectory, at its Vref, for the next run (a new config version)."""
    table, name = _load_trajectory(ctx, tid)
    path = str((_trajectory_dir(ctx) / f"{tid}.csv").resolve())
    with ctx.config_lock:
        data = config_to_data(ctx.runtime.config)
        data["trajectory"]["shape"] = {"kind": "table", "file": path}
        data["trajectory"]["reference_speed_m_s"] = table.reference_speed_m_s
        try:
            new = parse_config(data, "selected trajectory")
        except ConfigError as exc:
            raise HTTPException(422, detail=config_problems(exc)) from None
        return save_and_apply(ctx, new, client_label(request, principal), f"trajectory {name}")


# --------------------------------------------------------------------------- runs


def _view(ctx: ServerContext, name: str) -> RunView:
    info = find_log(ctx, name)
    if info.active:
        raise HTTPException(409, detail=f"{name!r} is being recorded; open it when the run has ended")
    path = log_file(ctx, name)
    st = path.stat()
    key = (name, st.st_size, st.st_mtime)
    with _views_lock:
        view = _views.get(key)
        if view is not None:
            _views.move_to_end(key)
            return view
    try:
        view = RunView.load(path)
    except RunFileError as exc:
        raise HTTPException(422, detail=str(exc)) from None
    with _views_lock:
        _views[key] = view
        while len(_views) > MAX_VIEWS:
            _views.popitem(last=False)
    return view


_outcomes: dict[tuple[str, int, float], RunOutcomeModel] = {}


@router.get("/runs", response_model=RunsResponse, responses=_errors(401), tags=["logs"])
def list_runs_with_outcome(ctx: Ctx, _: Viewer) -> RunsResponse:
    """Every run with its outcome: duration, last stop reason, max roll, distance."""
    runs: list[RunOutcomeModel] = []
    problems: dict[str, str] = {}
    for info in ctx.runtime.runs():
        if info.active:
            continue
        try:
            path = log_file(ctx, info.name)
            st = path.stat()
            key = (info.name, st.st_size, st.st_mtime)
            cached = _outcomes.get(key)
            if cached is None:
                o = RunView.load(path).outcome()
                cached = RunOutcomeModel(**o.as_json(), size_bytes=info.size_bytes, active=False)
                _outcomes[key] = cached
            runs.append(cached)
        except (RunFileError, HTTPException, OSError) as exc:
            problems[info.name] = str(getattr(exc, "detail", exc))
    return RunsResponse(runs=runs, problems=problems)


def _keep_import(ctx: ServerContext, imported: ImportedLog) -> None:
    out = ctx.settings.runs_dir / f"{imported.name}.mcap"
    if out.exists():  # an identical upload finished first
        raise HTTPException(409, detail=f"this file is already imported as {imported.name!r}")
    out.parent.mkdir(parents=True, exist_ok=True)
    imported.staged.replace(out)


@router.post(
    "/runs/import",
    response_model=ImportResponse,
    responses=_errors(400, 401, 403, 409, 413, 422) | JOB_RESPONSES,
    tags=["logs"],
    openapi_extra=_body("A zipped LabVIEW run folder (dataN.csv, configuration.xml, event.log) or a data CSV",
                        ["application/zip", "text/csv", "application/octet-stream"]),
)
async def import_run(
    ctx: Ctx, _: Operator, request: Request,
    filename: Annotated[str, Query(min_length=1, max_length=200)] = "upload.zip",
) -> ImportResponse:
    """Import an Autobike log with the current config (its sensor mapping) as a new run."""
    raw = await _read(request)
    async with _work_dir(ctx) as work:
        try:
            imported = await _jobs(request).run(
                "the log import", import_log, raw, filename, ctx.runtime.config, work, ctx.settings.runs_dir,
                timeout_s=IMPORT_TIMEOUT_S, request=request,
            )
        except AlreadyImported as exc:
            raise HTTPException(409, detail=str(exc)) from None
        except AutobikeFileError as exc:  # named after the upload: the server's own paths stay private
            raise _file_error(AutobikeFileError(safe_stem(filename, "upload"), exc.problems)) from None
        except ValueError as exc:
            raise HTTPException(422, detail=[{"loc": ["body"], "msg": str(exc), "type": "file"}]) from None
        await run_in_threadpool(_keep_import, ctx, imported)
    result = imported.result
    return ImportResponse(run=imported.name, rows=result.rows, duration_s=result.duration_s,
                          messages=sum(result.counts.values()), counts=result.counts, events=result.events,
                          files=result.files, warnings=result.warnings)


@router.post("/runs/{name}/replay", response_model=ReplayResponse,
             responses=_errors(400, 401, 403, 404, 409, 422) | JOB_RESPONSES, tags=["logs"])
async def replay_run_route(ctx: Ctx, _: Operator, name: LogName, request: Request) -> ReplayResponse:
    """Replay a run through the control cycle with the current config into a new run; its figures."""
    info = find_log(ctx, name)
    if info.active:
        raise HTTPException(409, detail=f"{name!r} is being recorded")
    path = log_file(ctx, name)
    target = f"replay-{name}"[:120] + f"-{secrets.token_hex(3)}"
    async with _work_dir(ctx) as work:
        staged = work / f"{target}.mcap"
        try:
            result = await _jobs(request).run(f"the replay of {name}", replay_log, path, ctx.runtime.config, staged,
                                              timeout_s=REPLAY_TIMEOUT_S, request=request)
        except (RunFileError, ValueError) as exc:
            raise HTTPException(422, detail=str(exc)) from None
        await run_in_threadpool(_keep_replay, ctx, staged, target)
    return ReplayResponse(run=target, **result.metrics.as_json(), final_state=result.final_state,
                          final_reason=result.final_reason, warnings=result.warnings)


def _keep_replay(ctx: ServerContext, staged: Path, target: str) -> None:
    out = ctx.settings.runs_dir / f"{target}.mcap"
    out.parent.mkdir(parents=True, exist_ok=True)
    staged.replace(out)


@router.get("/runs/{name}/player", response_model=PlayerIndex, responses=_errors(401, 404, 409, 422),
            tags=["player"])
def player_index(ctx: Ctx, _: Viewer, name: LogName) -> PlayerIndex:
    """The run's time span, topics and outcome: what a player loads first."""
    view = _view(ctx, name)
    info = find_log(ctx, name)
    return PlayerIndex(
        name=name, t_start_s=view.t_start, t_end_s=view.t_end, topics=view.topics,
        estimate_topic=view.estimate_topic(),
        outcome=RunOutcomeModel(**view.outcome().as_json(), size_bytes=info.size_bytes, active=False),
    )


@router.get("/runs/{name}/series", response_model=SeriesResponse, responses=_errors(401, 404, 409, 422),
            tags=["player"])
def player_series(
    ctx: Ctx, _: Viewer, name: LogName,
    topic: Annotated[str, Query(min_length=1, max_length=100)],
    fields: Annotated[str, Query(min_length=1, max_length=400, description="Comma-separated numeric fields")],
    t0: Annotated[float | None, Query(allow_inf_nan=False)] = None,
    t1: Annotated[float | None, Query(allow_inf_nan=False)] = None,
    max_points: Annotated[int, Query(ge=2, le=20000)] = 2000,
) -> SeriesResponse:
    """Fields of one topic over [t0, t1] (s), thinned to at most max_points: a plot's data."""
    view = _view(ctx, name)
    try:
        return SeriesResponse(**view.series(topic, [f.strip() for f in fields.split(",") if f.strip()],
                                            t0, t1, max_points))
    except KeyError as exc:
        raise HTTPException(422, detail=str(exc.args[0])) from None


@router.get("/runs/{name}/frame", response_model=FrameResponse, responses=_errors(401, 404, 409, 422),
            tags=["player"])
def player_frame(
    ctx: Ctx, _: Viewer, name: LogName,
    t_s: Annotated[float, Query(allow_inf_nan=False)],
    topics: Annotated[str | None, Query(max_length=1000, description="Comma-separated; default all")] = None,
) -> FrameResponse:
    """The newest message of each topic at t_s: the state at the scrub position."""
    view = _view(ctx, name)
    wanted = [t.strip() for t in topics.split(",") if t.strip()] if topics else None
    return FrameResponse(t_s=t_s, messages=view.frame(t_s, wanted))


@router.get("/runs/{name}/track", response_model=TrackResponse, responses=_errors(401, 404, 409, 422),
            tags=["player"])
def player_track(
    ctx: Ctx, _: Viewer, name: LogName, max_points: Annotated[int, Query(ge=2, le=20000)] = 2000
) -> TrackResponse:
    """The path (x, y from the estimate) and the GNSS fixes: the map's line."""
    return TrackResponse(**_view(ctx, name).track(max_points))

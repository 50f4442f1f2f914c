"""The browser player's hooks on the server: its vehicle in the 3D view, and the upload limit.

- ``PUT /api/scene/playback`` (viewer): the player (``web/lib/player.js``) sends the pose
  of the run it plays at the scrub time (and, once, the run's path); the 3D view draws a
  second vehicle there, in one colour, and its camera follows it. The live vehicle stays
  drawn where it is. Refused (409) while a run is in progress: a live run owns the view,
  and a run that starts removes the played vehicle. ``DELETE`` removes it;
  ``GET`` says what is shown.
- ``GET /api/uploads/limit``: the request body limit, so the browser refuses an oversized
  file before sending it (the server's ``BodyLimit`` answers 413 to anything bigger anyway).

The 3D scene is one for every browser: two players at once would move the same vehicle
(the last pose wins).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Request
from pydantic import BaseModel, ConfigDict, Field

from core.messages import SupervisorState
from server.api import ServerContext, _errors, context
from server.auth import Principal
from server.auth import viewer as viewer_dependency
from server.viser_scene import PlaybackPose, ViserScene

router = APIRouter(prefix="/api")
Viewer = Annotated[Principal, Depends(viewer_dependency)]
Ctx = Annotated[ServerContext, Depends(context)]
MAX_PATH_POINTS = 5000


class PlaybackRequest(BaseModel):
    """A pose, and optionally the played run's path (sent once, when the player opens a run)."""

    model_config = ConfigDict(extra="forbid")

    pose: PlaybackPose
    path: list[tuple[float, float]] | None = Field(
        None, max_length=MAX_PATH_POINTS, description="(east, north) in m, the run's frame"
    )


class PlaybackStatus(BaseModel):
    model_config = ConfigDict(frozen=True)

    available: bool = Field(description="The 3D view runs")
    pose: PlaybackPose | None = Field(description="The pose shown, or None")


class UploadLimit(BaseModel):
    model_config = ConfigDict(frozen=True)

    max_bytes: int = Field(description="Largest request body the server reads (bytes)")


def _scene(request: Request) -> ViserScene | None:
    web = getattr(request.app.state, "web", None)
    scene = getattr(web, "scene", None)
    return scene if isinstance(scene, ViserScene) else None


@router.get("/scene/playback", response_model=PlaybackStatus, responses=_errors(401), tags=["player"])
def playback_status(request: Request, _: Viewer) -> PlaybackStatus:
    """Whether the 3D view runs, and the pose the player has put there."""
    scene = _scene(request)
    return PlaybackStatus(available=scene is not None, pose=None if scene is None else scene.playback_pose)


@router.put(
    "/scene/playback", response_model=PlaybackStatus, responses=_errors(400, 401, 403, 409, 413, 422), tags=["player"]
)
def put_playback(ctx: Ctx, request: Request, _: Viewer, body: PlaybackRequest) -> PlaybackStatus:
    """Draw the played run's vehicle at ``pose`` in the 3D view (409 while a run is in progress)."""
    scene = _scene(request)
    if scene is None:
        raise HTTPException(409, detail="the 3D view is not running on this server")
    if ctx.runtime.status().state == SupervisorState.RUNNING:
        raise HTTPException(409, detail="a run is in progress: the 3D view shows the live vehicle")
    scene.show_playback(body.pose, body.path)
    return PlaybackStatus(available=True, pose=scene.playback_pose)


@router.delete("/scene/playback", response_model=PlaybackStatus, responses=_errors(401, 403), tags=["player"])
def delete_playback(request: Request, _: Viewer) -> PlaybackStatus:
    """Remove the played vehicle from the 3D view."""
    scene = _scene(request)
    if scene is not None:
        scene.hide_playback()
    return PlaybackStatus(available=scene is not None, pose=None)


@router.get("/uploads/limit", response_model=UploadLimit, responses=_errors(401), tags=["player"])
def upload_limit(ctx: Ctx, _: Viewer) -> UploadLimit:
    """The largest upload (request body) the server accepts."""
    return UploadLimit(max_bytes=ctx.settings.max_body_bytes)

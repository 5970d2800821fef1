"""The HTTP API (FastAPI): jobs in the shape of Ray Jobs / MLflow runs. See the README."""

from __future__ import annotations

import codecs
import hmac
import time
from collections.abc import AsyncIterator, Sequence
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from covgs_shared.messages import JOB_STATES
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from covgs_trainer.runners import RunnerUnavailable
from covgs_trainer.service import Conflict, FieldError, Submission, TrainerService
from covgs_trainer.store import JobRecord

LOG_CHUNK_MAX = 1 << 20


# ---------------------------------------------------------------------------- schema


class SubmitRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    task: str = Field(min_length=1, description="task name, e.g. hammering")
    datasets: list[str] = Field(description="paths of demonstration datasets on the trainer's disk")
    hyperparameters: dict[str, Any] = Field(
        default_factory=dict, description="TrainConfig fields; unknown or out-of-range ones are refused")
    submission_id: str | None = Field(
        default=None, min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.:-]+$",
        description="a client-chosen id: resubmitting the same request with it returns the same job")
    metadata: dict[str, Any] = Field(default_factory=dict, description="free-form, kept with the job")


class SubmitResponse(BaseModel):
    job_id: str
    submission_id: str | None
    created: bool = Field(description="false when submission_id named an existing job")


class Progress(BaseModel):
    step: int
    total: int
    fraction: float | None
    eta_seconds: float | None


class HistoryItem(BaseModel):
    time: float
    status: str
    message: str


class JobInfo(BaseModel):
    job_id: str
    submission_id: str | None
    status: str = Field(description=" | ".join(JOB_STATES))
    message: str
    task: str
    datasets: list[str]
    hyperparameters: dict[str, Any]
    config: dict[str, Any] = Field(description="the full training configuration, defaults filled in")
    metadata: dict[str, Any]
    created: float = Field(description="seconds since the epoch")
    started: float | None
    ended: float | None
    progress: Progress
    attempt: int = Field(description="how many times a worker started it (resumes count)")
    stop_requested: bool
    artifact: str = Field(description="file name of the model among the artifacts, when SUCCEEDED")
    final_metrics: dict[str, float]
    history: list[HistoryItem]


class JobList(BaseModel):
    jobs: list[JobInfo]


class LogChunk(BaseModel):
    offset: int
    next_offset: int = Field(description="pass it as offset to read on")
    size: int = Field(description="bytes in the log so far")
    text: str
    finished: bool = Field(description="the job is finished: the log will not grow")


class Metric(BaseModel):
    key: str
    value: float
    step: int
    time: float


class MetricList(BaseModel):
    metrics: list[Metric]
    next_offset: int


class Artifact(BaseModel):
    name: str
    size: int
    model: bool
    url: str


class ArtifactList(BaseModel):
    artifacts: list[Artifact]


class StopResponse(BaseModel):
    job_id: str
    status: str
    stopped: bool = Field(description="false when the job had already finished")


class DeleteResponse(BaseModel):
    job_id: str
    deleted: bool


class Health(BaseModel):
    status: str
    workers: int
    jobs: dict[str, int]
    ready: bool = Field(description="jobs left running by a previous trainer have been handled")


# ---------------------------------------------------------------------------- helpers


def field_name(loc: Sequence[str | int]) -> str:
    """("body", "datasets", 0) -> "datasets[0]"; ("body", "hyperparameters", "lr") ->
    "hyperparameters.lr"."""
    parts = list(loc)
    if parts and parts[0] in ("body", "query", "path", "header"):
        parts = parts[1:]
    out = ""
    for p in parts:
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            out += ("." if out else "") + str(p)
    return out or "body"


def _loc(field: str) -> list[str | int]:
    loc: list[str | int] = ["body"]
    for part in field.split("."):
        name, _, rest = part.partition("[")
        loc.append(name)
        while rest:
            idx, _, rest = rest.partition("]")
            loc.append(int(idx))
            rest = rest.lstrip("[")
    return loc


def _info(svc: TrainerService, rec: JobRecord, history: bool = True) -> JobInfo:
    artifacts = svc.store.artifacts_dir(rec.job_id)
    artifact = ""
    if rec.artifact:
        try:
            artifact = Path(rec.artifact).relative_to(artifacts.resolve()).as_posix()
        except ValueError:
            artifact = Path(rec.artifact).name
    return JobInfo(
        job_id=rec.job_id, submission_id=rec.submission_id, status=rec.status,
        message=rec.message, task=rec.task, datasets=rec.datasets,
        hyperparameters=rec.hyperparameters, config=rec.config, metadata=rec.metadata,
        created=rec.created, started=rec.started, ended=rec.ended,
        progress=Progress(step=rec.step, total=rec.total,
                          fraction=(rec.step / rec.total) if rec.total else None,
                          eta_seconds=rec.eta(time.time())),
        attempt=rec.attempt, stop_requested=rec.stop_requested, artifact=artifact,
        final_metrics=rec.final_metrics,
        history=[HistoryItem(time=h.time, status=h.status, message=h.message)
                 for h in svc.store.history(rec.job_id)] if history else [],
    )


def _job(svc: TrainerService, job_id: str) -> JobRecord:
    rec = svc.store.get(job_id)
    if rec is None:
        raise HTTPException(404, f"no job {job_id!r}")
    return rec


def _inside(base: Path, name: str) -> Path:
    path = (base / name).resolve()
    try:
        path.relative_to(base.resolve())
    except ValueError:
        raise HTTPException(404, f"no artifact {name!r}") from None
    if not path.is_file():
        raise HTTPException(404, f"no artifact {name!r}")
    return path


# ---------------------------------------------------------------------------- app


def create_app(svc: TrainerService) -> FastAPI:
    token = svc.config.token

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        svc.start()
        svc.announcer.ready(f"http://{svc.config.host}:{svc.config.port}")
        try:
            yield
        finally:
            svc.close()

    app = FastAPI(
        title="covgs trainer",
        description="Training jobs for covgs task functions: submit, follow, fetch the model.",
        version="1", lifespan=lifespan,
    )

    def authorize(request: Request) -> None:
        if token is None:
            return
        got = request.headers.get("authorization", "")
        scheme, _, value = got.partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(value.strip().encode(),
                                                                token.encode()):
            raise HTTPException(401, "missing or wrong bearer token",
                                headers={"WWW-Authenticate": "Bearer"})

    @app.exception_handler(RequestValidationError)
    async def on_invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        detail = []
        for e in exc.errors():
            loc = list(e.get("loc", ()))
            detail.append({"loc": loc, "field": field_name(loc), "msg": e.get("msg", ""),
                           "type": e.get("type", "")})
        return JSONResponse({"detail": detail}, status_code=422)

    @app.exception_handler(FieldError)
    async def on_field_error(request: Request, exc: FieldError) -> JSONResponse:
        detail = [{"loc": _loc(f), "field": f, "msg": m, "type": t} for f, m, t in exc.errors]
        return JSONResponse({"detail": detail}, status_code=exc.status_code)

    @app.exception_handler(RunnerUnavailable)
    async def on_no_runner(request: Request, exc: RunnerUnavailable) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=503)

    @app.get("/healthz", response_model=Health, tags=["health"])
    def healthz() -> Health:
        return Health(status="ok", workers=svc.config.workers, jobs=svc.counts(),
                      ready=svc.recovered.is_set())

    api = APIRouter(prefix="/api", dependencies=[Depends(authorize)], tags=["jobs"])

    @api.post("/jobs", response_model=SubmitResponse, status_code=201,
              responses={200: {"model": SubmitResponse, "description": "an earlier submission"},
                         409: {"description": "submission_id used for another request"},
                         422: {"description": "a field is wrong; detail names it"}})
    def submit(body: SubmitRequest) -> Any:
        rec, created = svc.submit(Submission(
            task=body.task, datasets=list(body.datasets), hyperparameters=body.hyperparameters,
            submission_id=body.submission_id, metadata=body.metadata))
        out = SubmitResponse(job_id=rec.job_id, submission_id=rec.submission_id, created=created)
        return out if created else JSONResponse(out.model_dump(), status_code=200)

    @api.get("/jobs", response_model=JobList)
    def list_jobs(status: str | None = Query(default=None, pattern="^(" + "|".join(JOB_STATES) + ")$")
                  ) -> JobList:
        return JobList(jobs=[_info(svc, r) for r in svc.store.list_jobs(status)])

    @api.get("/jobs/{job_id}", response_model=JobInfo)
    def get_job(job_id: str) -> JobInfo:
        return _info(svc, _job(svc, job_id))

    @api.get("/jobs/{job_id}/logs", response_model=LogChunk)
    def get_logs(job_id: str, offset: int = Query(default=0, ge=0),
                 limit: int = Query(default=LOG_CHUNK_MAX, ge=1, le=LOG_CHUNK_MAX)) -> LogChunk:
        rec = _job(svc, job_id)
        path = svc.store.log_path(job_id)
        size = path.stat().st_size if path.exists() else 0
        data = b""
        if path.exists() and offset < size:
            with open(path, "rb") as f:
                f.seek(offset)
                data = f.read(limit)
        # never cut a UTF-8 character in two: the rest comes with the next read
        dec = codecs.getincrementaldecoder("utf-8")(errors="replace")
        text = dec.decode(data, final=False)
        used = len(data) - len(dec.getstate()[0])
        return LogChunk(offset=offset, next_offset=offset + used if data else max(offset, 0),
                        size=size, text=text, finished=rec.finished)

    @api.get("/jobs/{job_id}/metrics", response_model=MetricList)
    def get_metrics(job_id: str, key: str | None = None,
                    offset: int = Query(default=0, ge=0)) -> MetricList:
        _job(svc, job_id)
        rows = svc.store.metrics(job_id, key, offset)
        return MetricList(metrics=[Metric(key=r.key, value=r.value, step=r.step, time=r.time)
                                   for r in rows], next_offset=offset + len(rows))

    @api.get("/jobs/{job_id}/artifacts", response_model=ArtifactList)
    def list_artifacts(job_id: str) -> ArtifactList:
        info = _info(svc, _job(svc, job_id), history=False)
        base = svc.store.artifacts_dir(job_id)
        items = []
        if base.is_dir():
            for p in sorted(base.rglob("*")):
                if p.is_file():
                    name = p.relative_to(base).as_posix()
                    items.append(Artifact(name=name, size=p.stat().st_size,
                                          model=name == info.artifact,
                                          url=f"/api/jobs/{job_id}/artifacts/{name}"))
        return ArtifactList(artifacts=items)

    @api.get("/jobs/{job_id}/artifacts/{name:path}", response_class=FileResponse)
    def get_artifact(job_id: str, name: str) -> FileResponse:
        _job(svc, job_id)
        path = _inside(svc.store.artifacts_dir(job_id), name)
        return FileResponse(path, filename=path.name)

    @api.get("/jobs/{job_id}/model", response_class=FileResponse)
    def get_model(job_id: str) -> FileResponse:
        info = _info(svc, _job(svc, job_id), history=False)
        if not info.artifact:
            raise HTTPException(404, f"job {job_id} has no model (it is {info.status})")
        path = _inside(svc.store.artifacts_dir(job_id), info.artifact)
        return FileResponse(path, filename=path.name)

    @api.post("/jobs/{job_id}/stop", response_model=StopResponse)
    def stop_job(job_id: str) -> StopResponse:
        try:
            rec, stopped = svc.stop(job_id)
        except KeyError:
            raise HTTPException(404, f"no job {job_id!r}") from None
        return StopResponse(job_id=job_id, status=rec.status, stopped=stopped)

    @api.delete("/jobs/{job_id}", response_model=DeleteResponse,
                responses={409: {"description": "the job is PENDING or RUNNING"}})
    def delete_job(job_id: str) -> DeleteResponse:
        try:
            svc.delete(job_id)
        except KeyError:
            raise HTTPException(404, f"no job {job_id!r}") from None
        except Conflict as e:
            raise HTTPException(409, str(e)) from None
        return DeleteResponse(job_id=job_id, deleted=True)

    app.include_router(api)
    return app

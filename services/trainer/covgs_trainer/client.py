"""``covgs jobs``: submit and follow training jobs over the trainer's HTTP API.

    covgs jobs submit --dataset DIR [DIR...] --task hammering [--set lr=0.001] [--wait]
    covgs jobs list | get ID | logs ID [--follow] | stop ID | artifact ID --out FILE | delete ID

``--url`` defaults to ``$COVGS_TRAINER_URL`` or http://127.0.0.1:8765, ``--token`` to
``$COVGS_TRAINER_TOKEN``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx

DEFAULT_URL = "http://127.0.0.1:8765"
TERMINAL = ("SUCCEEDED", "FAILED", "STOPPED")


class ApiError(RuntimeError):
    def __init__(self, status: int, detail: Any) -> None:
        self.status = status
        self.detail = detail
        super().__init__(f"HTTP {status}: {format_detail(detail)}")


def format_detail(detail: Any) -> str:
    if isinstance(detail, list):
        return "; ".join(f"{d.get('field', '?')}: {d.get('msg', '')}" if isinstance(d, dict)
                         else str(d) for d in detail)
    return str(detail)


class TrainerClient:
    """A thin typed wrapper of the HTTP API (the CLI and the tests use it)."""

    def __init__(self, url: str = DEFAULT_URL, token: str | None = None,
                 timeout: float = 30.0) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=timeout)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> TrainerClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _call(self, method: str, path: str, **kw: Any) -> httpx.Response:
        r = self.http.request(method, path, **kw)
        if r.status_code >= 400:
            try:
                detail = r.json().get("detail", r.text)
            except ValueError:
                detail = r.text
            raise ApiError(r.status_code, detail)
        return r

    def submit(self, datasets: list[str], task: str, hyperparameters: dict[str, Any] | None = None,
               submission_id: str | None = None, metadata: dict[str, Any] | None = None
               ) -> dict[str, Any]:
        body: dict[str, Any] = {"task": task, "datasets": datasets,
                                "hyperparameters": hyperparameters or {},
                                "metadata": metadata or {}}
        if submission_id:
            body["submission_id"] = submission_id
        return dict(self._call("POST", "/api/jobs", json=body).json())

    def jobs(self, status: str | None = None) -> list[dict[str, Any]]:
        params = {"status": status} if status else {}
        return list(self._call("GET", "/api/jobs", params=params).json()["jobs"])

    def job(self, job_id: str) -> dict[str, Any]:
        return dict(self._call("GET", f"/api/jobs/{job_id}").json())

    def logs(self, job_id: str, offset: int = 0) -> dict[str, Any]:
        return dict(self._call("GET", f"/api/jobs/{job_id}/logs", params={"offset": offset}).json())

    def metrics(self, job_id: str, key: str | None = None, offset: int = 0) -> list[dict[str, Any]]:
        params: dict[str, Any] = {"offset": offset}
        if key:
            params["key"] = key
        return list(self._call("GET", f"/api/jobs/{job_id}/metrics", params=params)
                    .json()["metrics"])

    def artifacts(self, job_id: str) -> list[dict[str, Any]]:
        return list(self._call("GET", f"/api/jobs/{job_id}/artifacts").json()["artifacts"])

    def download(self, job_id: str, out: Path, name: str | None = None) -> Path:
        path = f"/api/jobs/{job_id}/artifacts/{name}" if name else f"/api/jobs/{job_id}/model"
        with self.http.stream("GET", path) as r:
            if r.status_code >= 400:
                r.read()
                raise ApiError(r.status_code, r.json().get("detail", r.text))
            tmp = out.with_name(out.name + ".part")
            with open(tmp, "wb") as f:
                for chunk in r.iter_bytes():
                    f.write(chunk)
            tmp.replace(out)
        return out

    def stop(self, job_id: str) -> dict[str, Any]:
        return dict(self._call("POST", f"/api/jobs/{job_id}/stop").json())

    def delete(self, job_id: str) -> dict[str, Any]:
        return dict(self._call("DELETE", f"/api/jobs/{job_id}").json())

    def follow_logs(self, job_id: str, poll: float = 0.5) -> Iterator[str]:
        offset = 0
        while True:
            chunk = self.logs(job_id, offset)
            if chunk["text"]:
                yield chunk["text"]
            offset = chunk["next_offset"]
            if chunk["finished"] and offset >= chunk["size"]:
                return
            if not chunk["text"]:
                time.sleep(poll)


def parse_value(text: str) -> Any:
    """``--set`` values are JSON when they parse (numbers, true, lists), else strings."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def parse_pairs(items: list[str], flag: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise ValueError(f"{flag} wants key=value, got {item!r}")
        out[key.strip()] = parse_value(value)
    return out


def wait(client: TrainerClient, job_id: str, poll: float = 0.5) -> int:
    """A progress bar fed from the API until the job ends; 0 when it SUCCEEDED."""
    from tqdm import tqdm

    bar = tqdm(total=None, unit="step", desc=job_id, dynamic_ncols=True, file=sys.stderr)
    unreachable = False
    try:
        while True:
            try:
                job = client.job(job_id)
            except httpx.TransportError:
                # the trainer may be restarting; its jobs resume, so keep following
                if not unreachable:
                    bar.write("trainer unreachable; retrying")
                unreachable = True
                time.sleep(poll)
                continue
            unreachable = False
            prog = job["progress"]
            if prog["total"] and bar.total != prog["total"]:
                bar.total = prog["total"]
            bar.n = prog["step"]
            bar.set_postfix_str(job["status"], refresh=False)
            bar.refresh()
            if job["status"] in TERMINAL:
                break
            time.sleep(poll)
    finally:
        bar.close()
    print(f"{job_id} {job['status']}: {job['message']}")
    return 0 if job["status"] == "SUCCEEDED" else 1


def _fmt_time(t: float | None) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t)) if t else "-"


def _print_list(jobs: list[dict[str, Any]]) -> None:
    if not jobs:
        print("no jobs")
        return
    print(f"{'JOB':<18} {'STATUS':<10} {'TASK':<12} {'PROGRESS':>11}  {'CREATED':<19}  MESSAGE")
    for j in jobs:
        p = j["progress"]
        prog = f"{p['step']}/{p['total']}" if p["total"] else "-"
        print(f"{j['job_id']:<18} {j['status']:<10} {j['task']:<12} {prog:>11}  "
              f"{_fmt_time(j['created']):<19}  {j['message']}")


def build_parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="Training jobs on a covgs trainer.")
    p.add_argument("--url", default=os.environ.get("COVGS_TRAINER_URL", DEFAULT_URL),
                   help="the trainer (default $COVGS_TRAINER_URL or %(default)s)")
    p.add_argument("--token", default=os.environ.get("COVGS_TRAINER_TOKEN"),
                   help="bearer token (default $COVGS_TRAINER_TOKEN)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("submit", help="submit a job and print its id")
    s.add_argument("--dataset", nargs="+", action="extend", required=True, metavar="DIR",
                   help="demonstration datasets (paths on the trainer's machine)")
    s.add_argument("--task", default="hammering")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a hyperparameter (value parsed as JSON when it can be)")
    s.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE",
                   help="metadata kept with the job")
    s.add_argument("--submission-id", default=None,
                   help="retry-safe id: submitting again with it returns the same job")
    s.add_argument("--wait", action="store_true",
                   help="follow with a progress bar; exit non-zero unless the job succeeds")

    ls = sub.add_parser("list", help="list jobs")
    ls.add_argument("--status", default=None)
    ls.add_argument("--json", action="store_true")
    g = sub.add_parser("get", help="one job as JSON")
    g.add_argument("job_id")
    lg = sub.add_parser("logs", help="print a job's log")
    lg.add_argument("job_id")
    lg.add_argument("--follow", "-f", action="store_true", help="until the job ends")
    st = sub.add_parser("stop", help="stop a job (it checkpoints first)")
    st.add_argument("job_id")
    st.add_argument("--wait", action="store_true", help="until it has stopped")
    w = sub.add_parser("wait", help="follow a job with a progress bar until it ends")
    w.add_argument("job_id")
    a = sub.add_parser("artifact", help="download a job's model (or another artifact)")
    a.add_argument("job_id")
    a.add_argument("--out", type=Path, required=True)
    a.add_argument("--name", default=None, help="artifact name (default: the model)")
    d = sub.add_parser("delete", help="delete a finished job and its files")
    d.add_argument("job_id")
    return p


def main(argv: list[str] | None = None, prog: str = "covgs jobs") -> int:
    parser = build_parser(prog)
    ns = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    client = TrainerClient(ns.url, ns.token)
    try:
        return _run(ns, client, parser)
    except ApiError as e:
        print(f"{prog} {ns.command}: {e}", file=sys.stderr)
        return 1
    except httpx.TransportError as e:
        print(f"{prog} {ns.command}: cannot reach the trainer at {ns.url}: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    finally:
        client.close()


def _run(ns: argparse.Namespace, client: TrainerClient, parser: argparse.ArgumentParser) -> int:
    if ns.command == "submit":
        try:
            hp = parse_pairs(ns.set, "--set")
            meta = parse_pairs(ns.meta, "--meta")
        except ValueError as e:
            parser.error(str(e))
        # the trainer resolves paths against its own folder; send what the user meant
        datasets = [str(Path(d).expanduser().resolve()) for d in ns.dataset]
        out = client.submit(datasets, ns.task, hp, ns.submission_id, meta)
        print(out["job_id"], flush=True)
        return wait(client, out["job_id"]) if ns.wait else 0
    if ns.command == "list":
        jobs = client.jobs(ns.status)
        if ns.json:
            print(json.dumps(jobs, indent=2))
        else:
            _print_list(jobs)
        return 0
    if ns.command == "get":
        print(json.dumps(client.job(ns.job_id), indent=2))
        return 0
    if ns.command == "logs":
        if ns.follow:
            for text in client.follow_logs(ns.job_id):
                sys.stdout.write(text)
                sys.stdout.flush()
        else:
            offset = 0
            while True:  # a long log comes in chunks
                chunk = client.logs(ns.job_id, offset)
                sys.stdout.write(chunk["text"])
                if chunk["next_offset"] >= chunk["size"] or not chunk["text"]:
                    break
                offset = chunk["next_offset"]
        return 0
    if ns.command == "stop":
        out = client.stop(ns.job_id)
        if not out["stopped"]:
            print(f"{ns.job_id} had already finished ({out['status']})")
            return 0
        print(f"{ns.job_id}: stop requested")
        if ns.wait:
            wait(client, ns.job_id)
        return 0
    if ns.command == "wait":
        return wait(client, ns.job_id)
    if ns.command == "artifact":
        path = client.download(ns.job_id, ns.out, ns.name)
        print(path)
        return 0
    if ns.command == "delete":
        client.delete(ns.job_id)
        print(f"{ns.job_id} deleted")
        return 0
    parser.error(f"unknown command {ns.command}")
    return 2

"""``espin serve``: the JSON API through FastAPI's TestClient (no network), the real server on a
loopback port, and the served page in headless Chromium."""

from __future__ import annotations

import ipaddress
import json
import socket
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import uvicorn
from browser import browser  # noqa: F401  (the module's Chromium fixture)
from fastapi.testclient import TestClient

from planner.cli import main
from planner.cli.serve import loopback_host
from planner.cli.serve_app import MAX_BODY_BYTES, Resident, create_app
from planner.core.errors import ConfigError
from planner.plan import MESH_PATH_KEYS, Plan, digest_state

REPO = Path(__file__).resolve().parent.parent
PHANTOM = REPO / "phantoms" / "default.stl"
TIME_KEYS = ("time_s",)


@pytest.fixture(scope="module")
def resident(robot):
    return Resident(PHANTOM, robot)


@pytest.fixture(scope="module")
def client(resident):
    return TestClient(create_app(resident), client=("127.0.0.1", 50000))


@pytest.fixture(scope="module")
def served_rmb(client):
    r = client.post("/api/plan", json={"target": "RMB"})
    assert r.status_code == 200, r.text
    return r.json()


def _untimed(d):
    """``d`` without the wall-clock fields (time_s) at any depth."""
    if isinstance(d, dict):
        return {k: _untimed(v) for k, v in d.items() if k not in TIME_KEYS}
    return d


def test_the_served_plan_is_the_plan_espin_plan_writes(client, served_rmb, tmp_path):
    assert served_rmb["ok"] and served_rmb["certificate"]["ok"]
    r = client.get(served_rmb["plan_url"])
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/json")
    served = r.json()
    assert main(["plan", "--phantom", str(PHANTOM), "--target", "RMB", "--no-figures", "--out", str(tmp_path)]) == 0
    cli = json.loads((tmp_path / "plan.json").read_text())
    # the same certificate but for its time and so its digest; each digest binds its own plan
    assert _untimed(served["certificate"]) | {"digest": None} == _untimed(cli["certificate"]) | {"digest": None}
    assert digest_state(Plan.from_dict(served)) == digest_state(Plan.from_dict(cli)) == "ok"
    where = lambda ph: {k: v for k, v in ph.items() if k not in MESH_PATH_KEYS}  # noqa: E731 (a file's own paths)
    assert served["target"] == cli["target"] and where(served["phantom"]) == where(cli["phantom"])
    assert [s["knots"] for s in served["segments"]] == [s["knots"] for s in cli["segments"]]


def test_bad_requests_get_a_clear_json_error_and_the_server_keeps_serving(client, resident, served_rmb):
    cases = [
        (dict(json={"target": "NOPE"}), 422, "config"),
        (dict(json={"target": "1000,1000,1000"}), 422, None),  # a point outside the airway
        (dict(json={"wall_mm": [1e4, 0, 0]}), 422, "config"),
        (dict(json={"path": "/etc/passwd"}), 422, "config"),
        (dict(content=b"not json", headers={"content-type": "application/json"}), 422, "bad_request"),
        (dict(content=b"x" * (10 * 1024 * 1024), headers={"content-type": "application/json"}), 413, "too_large"),
    ]
    for kwargs, status, reason in cases:
        r = client.post("/api/plan", **kwargs)
        assert r.status_code == status, (kwargs.get("json"), r.text)
        err = r.json()["error"]
        assert err["message"] and (reason is None or err["reason"] == reason)
    for path in ("/etc/passwd", "/api/plan/../../phantoms/default.stl", "/api/plan/nosuchplan.json", "/view/nosuch"):
        r = client.get(path)
        assert r.status_code == 404 and r.json()["error"]["reason"] == "not_found"
    assert resident.lock.acquire(blocking=False)  # a plan is being made ...
    try:
        r = client.post("/api/plan", json={"target": "LMB"})
        assert r.status_code == 409 and r.json()["error"]["reason"] == "busy"
    finally:
        resident.lock.release()
    assert client.get("/api/phantom").json()["name"] == "default.stl"  # ... and it still answers
    assert client.get(served_rmb["plan_url"]).status_code == 200
    assert MAX_BODY_BYTES == 64 * 1024


def test_a_wall_point_is_planned_at_the_nearest_centreline(resident):
    b = resident.tree.branch("RMB")
    mid = b.points_mm[len(b.points_mm) // 2]
    wall = mid + np.array([b.radius_mm[len(b.points_mm) // 2], 0, 0])
    assert resident.target_spec({"wall_mm": wall.tolist()}).startswith("RMB@")
    with pytest.raises(ConfigError):
        resident.target_spec({"wall_mm": [0, 0]})


def test_it_binds_only_to_loopback():
    assert loopback_host("127.0.0.1") == "127.0.0.1" and loopback_host("::1") == "::1"
    for host in ("0.0.0.0", "192.168.1.10", "example.org", "::"):
        with pytest.raises(ConfigError):
            loopback_host(host)
    assert main(["serve", str(PHANTOM), "--host", "0.0.0.0"]) == ConfigError.exit_code


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def live_server(resident):
    port = _free_port()
    srv = uvicorn.Server(uvicorn.Config(create_app(resident), host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not srv.started:
        assert time.monotonic() < deadline and thread.is_alive(), "the server did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}", srv
    srv.should_exit = True
    thread.join(timeout=30)


def test_the_real_server_answers_on_loopback_only(live_server):
    url, srv = live_server
    r = httpx.get(url + "/api/phantom", trust_env=False, timeout=30)
    assert r.status_code == 200 and r.json()["frame"] in ("LPS", "RAS")
    bound = [sock.getsockname()[0] for s in srv.servers for sock in s.sockets]
    assert bound and all(ipaddress.ip_address(a).is_loopback for a in bound)


STATUS = "(document.getElementById('espin-status') || {textContent: ''}).textContent"


def test_the_served_page_draws_and_a_click_on_the_wall_yields_a_plan(browser, live_server, resident):  # noqa: F811
    browser.open(live_server[0] + "/")
    assert browser.wait(f"{STATUS}.startsWith('ready') && {STATUS}").endswith("errors: none")
    b = resident.tree.branch("RMB")
    i = len(b.points_mm) // 2
    wall = (b.points_mm[i] + np.array([b.radius_mm[i], 0, 0])).tolist()
    # a click on the wall: plotly's click event with the point the user hit
    browser.evaluate("var gd = document.getElementById('espin-view'); "
                     f"gd.emit('plotly_click', {{points: [{{x: {wall[0]}, y: {wall[1]}, z: {wall[2]}, "
                     "data: {name: 'airway wall'}}]});")
    status = browser.wait(f"({STATUS}.startsWith('planned') || {STATUS}.startsWith('refused')) && {STATUS}")
    assert status.startswith("planned") and status.endswith("errors: none"), status
    assert "plan.json" in browser.evaluate("document.getElementById('espin-result').innerHTML")
    assert browser.errors == []

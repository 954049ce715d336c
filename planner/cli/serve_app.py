"""The resident planner behind ``espin serve``: one phantom loaded once, the pipeline of ``espin plan``
(planning/pipeline.py :class:`PhantomPlanner`, the same settings), and a small JSON API (FastAPI).

    GET  /                      the page: the airway in 3D; click the wall, pick a branch, or give a point
    GET  /api/phantom           the phantom: name, frame, branches, suggested targets
    POST /api/plan              {"target": "RMB@0.8" | "X,Y,Z"} or {"wall_mm": [x, y, z]} or
                                {"lesion_mm": [x, y, z]} -> the certified plan's summary, or the refusal
    GET  /api/plan/{id}.json    that plan as the plan.json ``espin plan`` writes for the same target
    GET  /view/{id}             that plan in the 3D viewer (``espin view``)

Only the phantom given at start is read: no request names a file. A request body over
:data:`MAX_BODY_BYTES` is refused (413) before it is read; a request while a plan is being made is
refused (409, reason ``busy``: not queued, so that a click never waits behind another); anything
else that cannot be answered is a JSON ``{"error": {"reason", "message"}}`` with a 4xx status, and
the server keeps serving. A prepared :class:`PhantomPlanner` is kept per target route (the smooth
SDF and the problem are built for the routes they are asked), so a target asked again is planned
without building anything; plans are kept by id for the life of the process.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import threading
from pathlib import Path

import numpy as np
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from planner.cli import plan as plan_cmd
from planner.core.atomic import plain
from planner.core.errors import ConfigError, EspinError
from planner.figures import view3d
from planner.plan import Plan
from planner.planning.pipeline import PhantomPlanner
from planner.world.phantom import load_phantom
from planner.world.targets import resolve_target

MAX_BODY_BYTES = 64 * 1024
"""Largest request body accepted, bytes (a target is a few dozen)."""


def plan_defaults() -> argparse.Namespace:
    """``espin plan``'s options with nothing typed: the settings every served plan is made with."""
    p = argparse.ArgumentParser()
    plan_cmd.add_arguments(p)
    return p.parse_args([])


def plan_text(plan: Plan) -> str:
    """The plan as ``espin plan`` writes plan.json (same JSON, same layout)."""
    return json.dumps(plain(plan.to_dict()), indent=1, allow_nan=False) + "\n"


class Resident:
    """The phantom, its prepared planners by route, and the plans made, behind one lock."""

    def __init__(self, phantom_path: Path, robot, args: argparse.Namespace | None = None):
        self.phantom_path = Path(phantom_path)
        self.robot = robot
        self.args = args or plan_defaults()
        self.settings = plan_cmd.plan_settings_from_args(self.args)
        self.phantom = load_phantom(self.phantom_path)
        self.tree = self.phantom.tree  # built now, not on the first click
        self.lock = threading.Lock()
        self.planners: dict[str, PhantomPlanner] = {}
        self.plans: dict[str, Plan] = {}
        self.views: dict[str, str] = {}

    def target_spec(self, body: dict) -> str:
        """The ``--target`` text of a request body; ConfigError for anything else."""
        if not isinstance(body, dict) or len(body) != 1:
            raise ConfigError('give one of {"target": "RMB@0.8" or "X,Y,Z"}, {"wall_mm": [x, y, z]}, '
                              '{"lesion_mm": [x, y, z]}')
        (key, value), = body.items()
        if key == "target" and isinstance(value, str) and 0 < len(value) <= 200:
            return value
        if key in ("wall_mm", "lesion_mm"):
            return self._nearest_centreline(value, key)
        raise ConfigError(f"{key!r}: give a target name or X,Y,Z text, or wall_mm / lesion_mm as three numbers")

    def _nearest_centreline(self, value, key: str) -> str:
        """``BRANCH@fraction`` of the centreline point nearest to a wall or lesion point (mm)."""
        try:
            p = np.asarray(value, float).reshape(3)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: three numbers (mm, phantom frame), got {value!r}") from None
        if not np.all(np.isfinite(p)):
            raise ConfigError(f"{key}: the coordinates must be finite numbers (mm)")
        best = None
        for b in self.tree.branches:
            d = np.linalg.norm(b.points_mm - p, axis=1)
            i = int(np.argmin(d))
            if best is None or d[i] < best[0]:
                best = (float(d[i]), b.name, i / max(len(b.points_mm) - 1, 1))
        limit = 3.0 * max(float(np.max(b.radius_mm)) for b in self.tree.branches)
        if best is None or best[0] > limit:
            raise ConfigError(f"{key} {p.tolist()} is {best[0] if best else float('inf'):.0f} mm from every airway "
                              f"centreline of {self.phantom.path.name}: not on this airway")
        return f"{best[1]}@{min(max(best[2], 0.0), 1.0):.3f}"

    def plan(self, spec: str) -> tuple[str, Plan]:
        """(id, certified plan) for ``--target spec``, as ``espin plan`` makes it; EspinError when refused."""
        goal = resolve_target(self.phantom, spec)
        key = hashlib.sha256(np.ascontiguousarray(goal.route_points_mm).tobytes()).hexdigest()[:16]
        prepared = self.planners.get(key)
        if prepared is None:
            prepared = self.planners[key] = PhantomPlanner(self.phantom, self.robot, self.settings, [goal])
        done = prepared.plan(goal)
        text = plan_text(done.plan)
        plan_id = hashlib.sha256(text.encode()).hexdigest()[:16]
        self.plans[plan_id] = done.plan
        return plan_id, done.plan

    def view(self, plan_id: str) -> str:
        if plan_id not in self.views:
            self.views[plan_id] = view3d.viewer_html(view3d.scene(self.plans[plan_id], self.phantom, self.robot))
        return self.views[plan_id]


def error(status: int, reason: str, message: str) -> JSONResponse:
    return JSONResponse({"error": {"reason": reason, "message": message}}, status_code=status)


def summary(plan_id: str, plan: Plan) -> dict:
    return plain({"ok": True, "id": plan_id, "target": plan.target, "certificate": plan.certificate,
                  "metrics": plan.metrics, "plan_url": f"/api/plan/{plan_id}.json", "view_url": f"/view/{plan_id}"})


PAGE_FORM = """<div style="padding:6px">
<label>branch <select id="espin-branch">%s</select></label> <button id="espin-go-branch">plan</button>
<label>or point X,Y,Z mm <input id="espin-point" size="18"></label> <button id="espin-go-point">plan</button>
<span style="color:#555">or click the airway wall</span>
<div id="espin-result" style="margin-top:4px">no plan yet</div>
<div id="espin-status" style="display:none">loading</div>
</div>"""

PAGE_SCRIPT = """
var gd = document.getElementById('{plot_id}');
function espinShow(r) {
  var el = document.getElementById('espin-result');
  if (r.ok) {
    el.innerHTML = 'certified: ' + r.target.name + ', min clearance ' + r.certificate.min_clearance_mm.toFixed(2) +
      ' mm; <a href="' + r.plan_url + '" download="plan.json">plan.json</a> <a href="' + r.view_url + '">3D view</a>';
  } else {
    el.textContent = 'refused (' + r.error.reason + '): ' + r.error.message;
  }
  document.getElementById('espin-status').textContent = (r.ok ? 'planned ' + r.id : 'refused ' + r.error.reason) +
    (window.espinErrors.length ? ' errors: ' + window.espinErrors.join(' | ') : ' errors: none');
}
function espinAsk(body) {
  document.getElementById('espin-result').textContent = 'planning ...';
  document.getElementById('espin-status').textContent = 'planning';
  fetch('/api/plan', {method: 'POST', headers: {'Content-Type': 'application/json'}, body: JSON.stringify(body)})
    .then(function (r) { return r.json(); }).then(espinShow, function (e) { window.espinErrors.push(String(e)); });
}
document.getElementById('espin-go-branch').onclick = function () {
  espinAsk({target: document.getElementById('espin-branch').value}); };
document.getElementById('espin-go-point').onclick = function () {
  espinAsk({target: document.getElementById('espin-point').value}); };
gd.on('plotly_click', function (e) {
  var p = e.points && e.points[0];
  if (p && p.data && p.data.name === 'airway wall') espinAsk({wall_mm: [p.x, p.y, p.z]});
});
document.getElementById('espin-status').textContent = 'ready' +
  (window.espinErrors.length ? ' errors: ' + window.espinErrors.join(' | ') : ' errors: none');
"""
"""The page's own script: the form and wall clicks POST to /api/plan; #espin-status says what
happened (for the browser test)."""


def _answer_errors_in_json(app: FastAPI) -> None:
    """Oversized bodies (413, before they are read), bodies that are not a JSON object (422) and
    unknown paths or methods (404, 405) as ``{"error": {"reason", "message"}}``."""

    @app.middleware("http")
    async def limit_body(request: Request, call_next):
        size = request.headers.get("content-length")
        if size is not None and (not size.isdigit() or int(size) > MAX_BODY_BYTES):
            return error(413, "too_large", f"request bodies are limited to {MAX_BODY_BYTES} bytes")
        if size is None and request.method in ("POST", "PUT", "PATCH"):
            return error(411, "length_required", "send a Content-Length")
        return await call_next(request)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        reason = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http")
        return error(exc.status_code, reason, f"{request.method} {request.url.path}: {exc.detail}")

    @app.exception_handler(RequestValidationError)
    async def bad_body(request: Request, exc: RequestValidationError):
        return error(422, "bad_request", 'the body must be one JSON object, e.g. {"target": "RMB"}')


def create_app(resident: Resident) -> FastAPI:
    """The FastAPI app over ``resident`` (no docs pages: the API is this module's docstring)."""
    app = FastAPI(title="espin serve", docs_url=None, redoc_url=None, openapi_url=None)
    page: dict[str, str] = {}

    _answer_errors_in_json(app)

    @app.get("/", response_class=HTMLResponse)
    def index():
        if "html" not in page:
            options = "".join(f'<option value="{n}">{n}</option>' for n in resident.tree.names())
            page["html"] = view3d.airway_html(view3d.airway_scene(resident.phantom), PAGE_FORM % options, PAGE_SCRIPT)
        return HTMLResponse(page["html"])

    @app.get("/api/phantom")
    def phantom_info():
        ph = resident.phantom
        return plain({"name": ph.path.name, "sha256": ph.sha256, "frame": ph.frame, "branches": resident.tree.names(),
                      "suggested_targets": [t["name"] for t in resident.tree.suggested_targets(
                          robot_diameter_mm=resident.robot.outer_diameter_mm)]})

    @app.post("/api/plan")
    def make_plan(body: dict):
        if not resident.lock.acquire(blocking=False):
            return error(409, "busy", "a plan is being made; ask again when it is done")
        try:
            plan_id, plan = resident.plan(resident.target_spec(body))
        except EspinError as e:
            return error(422, e.reason, str(e))
        finally:
            resident.lock.release()
        return summary(plan_id, plan)

    @app.get("/api/plan/{plan_id}.json")
    def get_plan(plan_id: str):
        plan = resident.plans.get(plan_id)
        if plan is None:
            return error(404, "not_found", f"no plan {plan_id!r} was made by this server")
        return Response(plan_text(plan), media_type="application/json",
                        headers={"Content-Disposition": 'attachment; filename="plan.json"'})

    @app.get("/view/{plan_id}", response_class=HTMLResponse)
    def view(plan_id: str):
        if plan_id not in resident.plans:
            return error(404, "not_found", f"no plan {plan_id!r} was made by this server")
        return HTMLResponse(resident.view(plan_id))

    return app

"""Two routes that differ only in where ``score()`` runs: inline on the event loop, or in
the thread pool (``run_in_threadpool``). ``bench/bench_inline.py`` drives both with wrk to
decide whether ``POST /v1/predict`` should score inline.

    ATGP_STORE=DIR python bench/inline_app.py --port 8002
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

import numpy as np
import uvicorn
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route

from app.bundles.load import load_served_model
from app.scoring import score

MODEL = load_served_model(os.environ.get("ATGP_STORE", "model_store"))


def _work(body: bytes) -> bytes:
    dh = np.asarray(json.loads(body)["dh"], dtype=np.float64)[None]
    s = score(MODEL, dh)
    out: dict[str, Any] = {
        "mean_mm": s.mean_mm[0].tolist(),
        "std_mm": s.std_mm[0].tolist(),
        "p_fail": s.p_fail[0].tolist(),
        "step_pass": s.step_pass[0].tolist(),
    }
    return json.dumps(out).encode()


async def inline(request: Request) -> Response:
    return Response(_work(await request.body()), media_type="application/json")


async def threadpool(request: Request) -> Response:
    return Response(await run_in_threadpool(_work, await request.body()), media_type="application/json")


async def ready(request: Request) -> Response:
    return JSONResponse({"ready": True})


app = Starlette(
    routes=[
        Route("/inline", inline, methods=["POST"]),
        Route("/threadpool", threadpool, methods=["POST"]),
        Route("/ready", ready),
    ]
)

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, required=True)
    args = parser.parse_args()
    uvicorn.run(app, host="127.0.0.1", port=args.port, log_level="warning", access_log=False)

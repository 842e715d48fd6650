"""The baseline for the service benchmark: a bare FastAPI app, one ``async def`` endpoint.

    python bench/baseline_app.py --port 8001

``POST /predict`` takes the same body as ``POST /v1/predict`` (``{"dh": 10 × 15}``), validates
it with a pydantic model the usual FastAPI way, does trivial numpy work on it and returns a
small JSON object. It runs under uvicorn exactly as ``app.api.server`` does (one worker, the
same loop and HTTP implementation, log level warning, no access log), so wrk against it
measures what the framework alone costs on this machine at the moment of the run:
``bench/bench_service.py`` quotes ``/v1/predict`` as a ratio of it.
"""

from __future__ import annotations

import argparse

import numpy as np
import uvicorn
from fastapi import FastAPI
from pydantic import BaseModel

app = FastAPI(title="baseline")


class Body(BaseModel):
    dh: list[list[float]]


@app.post("/predict")
async def predict(body: Body) -> dict[str, float]:
    dh = np.asarray(body.dh, dtype=np.float64)
    return {"sum": float(dh.sum()), "max": float(dh.max())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, required=True)
    args = parser.parse_args()
    uvicorn.run(app, host=args.host, port=args.port, workers=1, log_level="warning", access_log=False)


if __name__ == "__main__":
    main()

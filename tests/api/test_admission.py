"""The memory budget: cost estimates, the FIFO queue with its bounds and timeout, holds, reserve()."""

from __future__ import annotations

import asyncio
import io
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import pytest
from fastapi import Request
from fastapi.responses import JSONResponse

from app.api import admission
from app.api.admission import TRIM_AFTER_BYTES, Budget, Hold, reserve
from app.api.body import JSON, NPY, read_body
from app.api.cost import SMALL_BODY, body_cost, estimate, npy_header
from app.api.errors import ApiProblem
from app.api.main import create_app
from app.api.metrics import Metrics
from app.api.settings import Settings

from . import fake
from .helpers import TestClient, assert_problem

MiB = 2**20


def npy(n: int, dtype: str = "<f8", fortran: bool = False) -> bytes:
    buffer = io.BytesIO()
    array = np.ones((n, 10, 15), dtype=dtype)
    np.save(buffer, np.asfortranarray(array) if fortran else array)
    return buffer.getvalue()


def run(test: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(test())  # type: ignore[arg-type]


def gauges(metrics: Metrics) -> tuple[float, float]:
    return metrics.budget_in_use._value.get(), metrics.queue_length._value.get()


def refused(metrics: Metrics, reason: str) -> float:
    return metrics.refused.labels(reason=reason)._value.get()


# -- estimates ----------------------------------------------------------------------------------------
def test_an_npy_estimate_grows_with_the_trajectories_and_the_answer() -> None:
    def cost(body: bytes, answer: Any = "npz") -> int:
        return body_cost(
            NPY, len(body), body, output=answer, max_body_bytes=2**27, max_json_trajectories=10
        ).cost

    body = npy(1000)
    by_answer = {answer: cost(body, answer) for answer in ("summary", "npz", "json")}
    # Scoring (with its out-of-domain fallback) costs more than an NPZ answer; a JSON answer ~9 kB
    # a trajectory, more than either.
    assert len(body) < by_answer["summary"] == by_answer["npz"] < by_answer["json"]
    assert by_answer["json"] - by_answer["npz"] > 1000 * 7000
    assert cost(npy(2000)) > cost(body)
    # A body that must be converted to C-order native float64 costs more, though float32 is half the size.
    for converted in (npy(1000, "<f4"), npy(1000, ">f8"), npy(1000, fortran=True)):
        assert cost(converted) > cost(body)


def test_an_estimate_scales_with_t_times_c_and_the_orientations_outputs() -> None:
    """A long path's trajectory costs as its T·C values and T steps of answers: the variable
    part of the estimate (less the fixed part and the body) grows with T·C, and an orientation
    tolerance's outputs (16 numbers a step instead of 9) make the per-step part dearer."""
    from conftest import ORIENTATION_STUDY

    from app.domain.study import SPEC_STUDY, Study
    from app.scoring import numbers_per_step

    def variable(steps: int, columns: int, numbers: int = 9, n: int = 100) -> int:
        body = 128 + n * steps * columns * 8
        total = estimate(body, output="json", npy=(n, False), shape=(steps, columns), per_step_numbers=numbers)
        return total - estimate(0, output="json", npy=(0, False), shape=(steps, columns)) - body

    small, long = variable(10, 15), variable(1000, 15)
    assert 95 * small < long < 105 * small  # 100 × the steps, 100 × the cost
    assert 1.9 * variable(100, 15) < variable(200, 15) < 2.1 * variable(100, 15)
    assert numbers_per_step(Study.from_dict(ORIENTATION_STUDY)) == 16 and numbers_per_step(SPEC_STUDY) == 9
    assert variable(100, 15, numbers=16) > 1.5 * variable(100, 15, numbers=9)


def test_an_npy_header_is_read_from_the_start_of_the_body() -> None:
    body = npy(3, ">f4", fortran=True)
    header = npy_header(body[:200])
    assert header is not None
    length, shape, dtype, fortran = header
    assert (shape, dtype.str, fortran) == ((3, 10, 15), ">f4", True) and body[length:] == np.ones(
        (3, 10, 15), ">f4"
    ).tobytes(order="F")
    assert npy_header(body[:20]) is None and npy_header(b"not an npy file" * 10) is None


def test_the_count_is_bounded_by_the_bytes_and_refused_arrays_cost_their_body_only() -> None:
    liar = npy(10)[:128]  # a header promising 10 trajectories, with no data
    assert body_cost(
        NPY, len(liar), liar, output="json", max_body_bytes=2**27, max_json_trajectories=10
    ).what.startswith("0 ")
    wrong = io.BytesIO()
    np.save(wrong, np.ones((1000, 10, 14)))
    body = wrong.getvalue()
    cost = body_cost(NPY, len(body), body, output="json", max_body_bytes=2**27, max_json_trajectories=10)
    assert cost.cost == estimate(len(body), npy=(0, False))


def test_a_chunked_npy_body_is_bounded_by_its_header_and_a_chunked_json_one_recosted() -> None:
    body = npy(100)
    chunked = body_cost(
        NPY, None, body[:SMALL_BODY], output="npz", max_body_bytes=2**27, max_json_trajectories=10
    )
    assert chunked.body_limit == len(body) and chunked.recost is None
    assert (
        chunked.cost
        == body_cost(NPY, len(body), body, output="npz", max_body_bytes=2**27, max_json_trajectories=10).cost
    )
    json_cost = body_cost(JSON, None, b"{", output="json", max_body_bytes=2**27, max_json_trajectories=10_000)
    assert json_cost.recost is not None and json_cost.body_limit is None
    assert json_cost.cost == estimate(2**27, max_json_trajectories=10_000) > json_cost.recost(10 * MiB, 10**6)


def test_a_json_estimate_is_an_upper_bound_until_its_numbers_are_counted() -> None:
    numbers = 10_000 * 150
    full, short = 20 * MiB, 6 * MiB  # the same numbers written with full precision, or as "1.0, "
    upper = estimate(full, max_json_trajectories=10_000)
    assert upper > estimate(full, numbers=numbers) > estimate(short, numbers=numbers)
    assert estimate(short) >= estimate(short, numbers=numbers)  # 4 bytes a number at least
    # Answers are costed for at most the JSON batch limit; more numbers are refused after parsing.
    limited = estimate(10 * MiB, numbers=numbers, max_json_trajectories=10)
    assert limited < estimate(10 * MiB, numbers=numbers, max_json_trajectories=10_000)
    got = body_cost(JSON, full, b"{", output="json", max_body_bytes=2**27, max_json_trajectories=10_000)
    assert got.cost == upper and got.recost is not None and got.recost(full, numbers) < upper


# -- the budget ---------------------------------------------------------------------------------------
def test_a_request_larger_than_the_whole_budget_is_a_413() -> None:
    metrics = Metrics()
    budget = Budget(100, 4, 1.0, metrics)
    with pytest.raises(ApiProblem) as raised:
        budget.check(101, "a test")
    assert raised.value.status == 413 and "a test" in raised.value.detail
    assert refused(metrics, "over_budget") == 1
    budget.check(100, "fits")


def test_waiters_are_admitted_in_order_as_the_budget_frees() -> None:
    async def test() -> None:
        metrics = Metrics()
        budget = Budget(100, 4, 5.0, metrics)
        assert budget.try_take(60) and not budget.try_take(50)
        order: list[str] = []

        async def wait(name: str, cost: int) -> None:
            await budget.wait(cost)
            order.append(name)

        big = asyncio.create_task(wait("big", 95))
        await asyncio.sleep(0)
        small = asyncio.create_task(wait("small", 10))
        await asyncio.sleep(0.01)
        assert gauges(metrics) == (60, 2) and not budget.try_take(10)  # nobody jumps the queue
        budget.release(60)
        await asyncio.wait_for(big, 1)
        assert order == ["big"] and budget.queued == 1 and budget.in_use == 95
        budget.release(95)
        await asyncio.wait_for(small, 1)
        assert order == ["big", "small"] and gauges(metrics) == (10, 0)

    run(test)


def test_a_full_queue_and_a_long_wait_are_503_with_retry_after() -> None:
    async def test() -> None:
        metrics = Metrics()
        budget = Budget(100, 1, 0.2, metrics)
        assert budget.try_take(100)
        first = asyncio.create_task(budget.wait(10))
        await asyncio.sleep(0.01)
        with pytest.raises(ApiProblem) as full:
            await budget.wait(10)
        with pytest.raises(ApiProblem) as late:
            await first
        for problem in (full.value, late.value):
            assert problem.status == 503 and problem.headers["Retry-After"] == "1"
        assert "ATGP_QUEUE_LENGTH" in full.value.detail and "ATGP_QUEUE_TIMEOUT_S" in late.value.detail
        assert refused(metrics, "queue_full") == 1 and refused(metrics, "queue_timeout") == 1
        assert gauges(metrics) == (100, 0)

    run(test)


def test_a_cancelled_waiter_gives_up_its_place_and_unblocks_the_rest() -> None:
    async def test() -> None:
        budget = Budget(100, 4, 5.0, Metrics())
        assert budget.try_take(50)
        head = asyncio.create_task(budget.wait(80))  # blocks the one behind it
        await asyncio.sleep(0)
        behind = asyncio.create_task(budget.wait(40))
        await asyncio.sleep(0.01)
        head.cancel()
        await asyncio.wait_for(behind, 1)
        assert budget.in_use == 90 and budget.queued == 0

    run(test)


def test_a_grant_that_arrives_as_the_waiter_gives_up_is_given_back() -> None:
    async def test() -> None:
        budget = Budget(100, 4, 5.0, Metrics())
        assert budget.try_take(100)
        waiter = asyncio.create_task(budget.wait(30))
        await asyncio.sleep(0.01)
        budget.release(100)  # grants the waiter ...
        waiter.cancel()  # ... which is cancelled before it runs again
        with pytest.raises(asyncio.CancelledError):
            await waiter
        assert budget.in_use == 0 and budget.queued == 0

    run(test)


def test_closing_refuses_the_waiting_and_later_waiters() -> None:
    async def test() -> None:
        budget = Budget(100, 4, 5.0, Metrics())
        assert budget.try_take(100)
        waiter = asyncio.create_task(budget.wait(10))
        await asyncio.sleep(0.01)
        budget.close(lambda: ApiProblem(503, "shutting-down", "bye"))
        for pending in (waiter, budget.wait(10)):
            with pytest.raises(ApiProblem, match="bye"):
                await pending
        assert budget.queued == 0 and budget.in_use == 100

    run(test)


def test_a_hold_is_released_when_the_request_and_its_threads_have_ended() -> None:
    budget = Budget(100, 4, 1.0, Metrics())
    hold = Hold(budget)
    assert budget.try_take(70)
    hold.add(70)
    hold.shrink(30)
    assert budget.in_use == 30 and hold.cost == 30
    hold.pin()
    hold.end()
    assert budget.in_use == 30  # a worker thread still runs for it
    hold.unpin()
    assert budget.in_use == 0 and hold.cost == 0
    hold.end()
    assert budget.in_use == 0


def test_a_large_release_hands_the_freed_memory_back(monkeypatch: pytest.MonkeyPatch) -> None:
    assert admission._TRIM is not None  # glibc's malloc_trim (Debian, the Docker image)
    admission._TRIM()
    trims: list[int] = []
    monkeypatch.setattr(admission, "_TRIM", lambda: trims.append(1))

    async def test() -> None:
        budget = Budget(1024 * MiB, 4, 1.0, Metrics())
        for cost in (TRIM_AFTER_BYTES, TRIM_AFTER_BYTES - 1):
            assert budget.try_take(cost)
            budget.release(cost)
            await asyncio.sleep(0.05)  # the trim runs in a thread

    run(test)
    assert trims == [1]  # the large release only


# -- reserve() ----------------------------------------------------------------------------------------
def test_a_route_can_reserve_what_its_body_does_not_show(tmp_path: Any) -> None:
    app = create_app(Settings(store=tmp_path, memory_budget_mb=10), source=fake.serving(fake.served_model()))

    async def analysis(request: Request) -> JSONResponse:
        await reserve(request, int(request.query_params["mib"]) * MiB, "a test analysis")
        body = await read_body(request, 2**30)  # not costed again
        guard = request.app.state.guard
        return JSONResponse({"in_use": guard.budget.in_use, "bytes": len(body)})

    app.router.add_route("/analysis", analysis, methods=["POST"])
    with TestClient(app) as client:
        got = client.post("/analysis?mib=4", content=b"x" * (SMALL_BODY + 1)).json()
        assert got == {"in_use": 4 * MiB, "bytes": SMALL_BODY + 1}
        assert_problem(client.post("/analysis?mib=11", content=b"{}"), 413)
        assert app.state.guard.budget.in_use == 0


def test_another_study_s_shape_scales_the_estimate() -> None:
    """Calibrated on SPEC's 10 × 15: an (n, 8, 15) body is n trajectories to a route serving
    that shape and refused (costed as its bytes) by one serving 10 × 15; its array costs 8·15
    float64s a trajectory and the per-step terms 8/10 of SPEC's."""
    buffer = io.BytesIO()
    np.save(buffer, np.ones((1000, 8, 15)))
    body = buffer.getvalue()
    kwargs: dict[str, Any] = {"output": "json", "max_body_bytes": 2**27, "max_json_trajectories": 10}
    named = body_cost(NPY, len(body), body, shape=(8, 15), **kwargs)
    assert named.what.startswith("1,000 ") and named.cost == estimate(len(body), npy=(1000, False), shape=(8, 15))
    assert body_cost(NPY, len(body), body, **kwargs).what.startswith("0 ")
    n, spec = 10_000, estimate(10 * MiB, npy=(10_000, True))
    assert estimate(10 * MiB, npy=(n, True), shape=(8, 15)) < spec < estimate(10 * MiB, npy=(n, True), shape=(20, 15))
    # JSON: n trajectories of 8 × 15 are fewer numbers than n of 10 × 15, and cost less.
    assert estimate(MiB, numbers=n * 120, shape=(8, 15)) < estimate(MiB, numbers=n * 150)


# -- per client: one API key's share ----------------------------------------------------------
def test_one_client_holds_at_most_its_share_and_its_waiter_blocks_nobody_else() -> None:
    async def test() -> None:
        budget = Budget(100, 4, 5.0, Metrics(), client_share=0.5)
        assert budget.client_capacity == 50 and budget.client_queue == 2
        assert budget.try_take(40, "mes")
        assert not budget.try_take(20, "mes")  # 60 > its 50, though the budget has room
        waiter = asyncio.create_task(budget.wait(20, "mes"))
        await asyncio.sleep(0.01)
        assert budget.queued == 1
        assert budget.try_take(50, "scada")  # passes mes's waiter: that one waits for mes alone
        assert budget.held == {"mes": 40, "scada": 50} and budget.in_use == 90
        budget.release(50, "scada")
        await asyncio.sleep(0.01)
        assert not waiter.done()  # room in the budget, none in mes's share
        budget.release(40, "mes")
        await asyncio.wait_for(waiter, 1)
        assert budget.held == {"mes": 20} and budget.queued == 0
        budget.release(20, "mes")
        assert budget.held == {} and budget.in_use == 0

    run(test)


def test_a_waiter_blocked_by_the_budget_still_keeps_its_place_in_line() -> None:
    """Shares do not let small requests starve a large one that waits for the budget itself."""
    async def test() -> None:
        budget = Budget(100, 4, 5.0, Metrics(), client_share=0.8)
        assert budget.try_take(60, "a")
        big = asyncio.create_task(budget.wait(70, "b"))  # fits b's share, not the budget
        await asyncio.sleep(0.01)
        assert not budget.try_take(10, "c")  # would jump b
        budget.release(60, "a")
        await asyncio.wait_for(big, 1)
        assert budget.held == {"b": 70}

    run(test)


def test_a_client_s_share_of_the_queue_and_a_request_beyond_its_share() -> None:
    async def test() -> None:
        metrics = Metrics()
        budget = Budget(100, 4, 5.0, metrics, client_share=0.5)
        assert budget.try_take(50, "mes")
        queued = [asyncio.create_task(budget.wait(10, "mes")) for _ in range(2)]
        await asyncio.sleep(0.01)
        with pytest.raises(ApiProblem) as full:
            await budget.wait(10, "mes")  # its 2 of the 4 places are taken
        assert full.value.status == 503 and "Retry-After" in full.value.headers
        assert "'mes'" in full.value.detail and "ATGP_CLIENT_SHARE" in full.value.detail
        other = asyncio.create_task(budget.wait(60, "scada"))  # the queue still has room for others
        await asyncio.sleep(0.01)
        assert budget.queued == 3
        with pytest.raises(ApiProblem) as over:
            budget.check(60, "a batch", "scada")
        assert over.value.status == 413 and "one API key's share" in over.value.detail
        budget.check(60, "a batch")  # no client: the whole budget
        assert refused(metrics, "over_share") == 1
        for task in (*queued, other):
            task.cancel()
        await asyncio.gather(*queued, other, return_exceptions=True)
        assert budget.queued == 0

    run(test)


def test_with_keys_a_batch_over_one_key_s_share_is_413_and_without_keys_it_runs(
    make_client: Any, tmp_path: Any
) -> None:
    from .helpers import bearer, write_keys

    keys = write_keys(tmp_path / "keys.json", {"mes": ["infer"]})
    body = npy(20_000)  # an estimate over a quarter of 512 MiB as JSON
    headers = {"Content-Type": NPY, **bearer(keys["mes"])}
    with make_client(memory_budget_mb=512, client_share=0.25, api_keys_file=tmp_path / "keys.json") as client:
        problem = assert_problem(client.post("/v1/predict/batch", content=body, headers=headers), 413)
        assert problem["type"].endswith(":over-share") and "ATGP_CLIENT_SHARE" in problem["detail"]
        assert client.post("/v1/predict/batch?summary_only=true", content=body, headers=headers).status_code == 200
    with make_client(memory_budget_mb=512, client_share=0.25) as client:
        assert client.post("/v1/predict/batch", content=body, headers={"Content-Type": NPY}).status_code == 200

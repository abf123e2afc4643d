"""The service's parts without a server: the dispatcher's order and bound, the sessions' bound and expiry, the
Prometheus text, the answer's schema against the localizer's JSON."""
import threading
import time

import numpy as np
import pytest

from sceneloc.localization.localizer import LocalizationResult
from sceneloc.serve.dispatch import Dispatcher, QueueFull
from sceneloc.serve.metrics import LATENCY_BUCKETS, Metrics, failure_kind
from sceneloc.serve.schemas import LocalizeParams, ResultRecord
from sceneloc.serve.sessions import SessionStore


def test_dispatcher_runs_in_arrival_order_and_a_session_one_at_a_time():
    d = Dispatcher(workers=2, max_queue=100)
    started, lock, active = [], threading.Lock(), {}
    overlap = []

    def job(i, key):
        def run():
            with lock:
                started.append(i)
                active[key] = active.get(key, 0) + 1
                if key is not None and active[key] > 1:
                    overlap.append(i)
            time.sleep(0.01)
            with lock:
                active[key] -= 1
            return i
        return run

    gate = threading.Event()
    blocker = d.submit(lambda: gate.wait(5))  # hold one worker so that the rest queue up
    futures = [d.submit(job(i, "s" if i % 2 else None), key="s" if i % 2 else None) for i in range(20)]
    gate.set()
    assert [f.result(5) for f in futures] == list(range(20)) and blocker.result(5)
    assert overlap == []  # frames of one session never ran at once
    session_order = [i for i in started if i % 2]
    assert session_order == sorted(session_order)  # and in the order they came
    d.close()


def test_dispatcher_refuses_beyond_its_queue_with_a_retry_time():
    d = Dispatcher(workers=1, max_queue=3)
    gate, started = threading.Event(), threading.Event()
    d.submit(lambda: (started.set(), gate.wait(5)))
    assert started.wait(5)  # the worker has taken it: the queue is empty
    waiting = [d.submit(lambda: 1) for _ in range(3)]
    with pytest.raises(QueueFull) as e:
        d.submit(lambda: 1)
    assert e.value.retry_after_s >= 1
    gate.set()
    assert [f.result(5) for f in waiting] == [1, 1, 1]
    d.close()


def test_sessions_are_bounded_and_expire():
    now = [0.0]
    store = SessionStore(max_sessions=100, timeout_s=60.0, clock=lambda: now[0])
    tracks = [store.get("room", f"s{i}")[0] for i in range(1000)]
    assert len(store) == 100 and store.dropped == 900
    assert store.get("room", "s999") == (tracks[999], False)  # a recent one is still there, the same track
    assert store.get("room", "s0")[1]  # the oldest were dropped: opened anew
    now[0] = 30.0
    store.get("room", "late")
    now[0] = 61.0  # all but "late" are older than the timeout
    assert len(store) == 1 and store.expired == 99  # 100 kept, one dropped for "late"
    assert store.get("other", "late")[1]  # sessions are per scene
    assert store.close("room", "late") and not store.close("room", "late")


def test_prometheus_text():
    m = Metrics()
    m.inc("sceneloc_queries_total", "room", "ok")
    m.inc("sceneloc_queries_total", "room", "ok")
    m.inc("sceneloc_failures_total", 'we"ird\nscene', "no_pose")
    for v in (0.004, 0.03, 20.0):
        m.observe("sceneloc_query_seconds", v, "room")
    m.gauge("sceneloc_queue_waiting", "Queries waiting.", lambda: 3)
    text = m.render()
    lines = text.splitlines()
    assert 'sceneloc_queries_total{scene="room",status="ok"} 2' in lines
    assert 'sceneloc_failures_total{scene="we\\"ird\\nscene",reason="no_pose"} 1' in lines
    assert 'sceneloc_query_seconds_bucket{scene="room",le="0.005"} 1' in lines
    assert 'sceneloc_query_seconds_bucket{scene="room",le="0.05"} 2' in lines
    assert 'sceneloc_query_seconds_bucket{scene="room",le="+Inf"} 3' in lines
    assert 'sceneloc_query_seconds_count{scene="room"} 3' in lines and "sceneloc_queue_waiting 3" in lines
    buckets = [ln for ln in lines if ln.startswith('sceneloc_query_seconds_bucket{scene="room"')]
    assert len(buckets) == len(LATENCY_BUCKETS) + 1
    assert all(ln.startswith("#") or len(ln.rsplit(" ", 1)) == 2 for ln in lines)
    assert failure_kind("only 14 inliers within 10 px (need 20)") == "too_few_inliers"
    assert failure_kind("implausible pose: camera 30.0 m from the scene centre") == "implausible_pose"


def test_answer_schema_is_the_localizer_json():
    """The OpenAPI schema of a result has exactly the fields LocalizationResult.to_dict writes."""
    ok = LocalizationResult("a.png", "ok", cam_from_world=np.eye(4), K=np.diag([500.0, 500.0, 1.0]) + 0,
                            intrinsics_source="given")
    ok.K[0, 2], ok.K[1, 2] = 320, 240
    for r in (ok, LocalizationResult("b.png", "failed", "no pose")):
        d = r.to_dict()
        assert set(d) == set(ResultRecord.model_fields)
        assert ResultRecord.model_validate(d).model_dump() == d
        back = LocalizationResult.from_dict(d)
        assert back.to_dict() == d


@pytest.mark.parametrize("params,error", [
    ({"fx": 500, "fy": 500, "cx": 320}, "all of fx, fy, cx, cy"),
    ({"fx": -5, "fy": 500, "cx": 320, "cy": 240}, "greater than 0"),
    ({"focal": float("nan")}, "finite"),
    ({"focal": 500, "fov": 60}, "one of"),
    ({"fov": 200}, "less than 180"),
    ({"session": "a b"}, "pattern"),
    ({"session": "x" * 129}, "at most 128"),
    ({"colour": "red"}, "Extra inputs"),
])
def test_bad_parameters(params, error):
    with pytest.raises(ValueError, match=error):
        LocalizeParams.model_validate(params)


def test_intrinsics_from_parameters():
    assert np.allclose(LocalizeParams(fov=90).K_for(640, 480), [[320, 0, 320], [0, 320, 240], [0, 0, 1]])
    assert np.allclose(LocalizeParams(focal=500).K_for(640, 480), [[500, 0, 320], [0, 500, 240], [0, 0, 1]])
    assert LocalizeParams().K_for(640, 480) is None


def test_the_listening_socket_is_tcp_so_answers_are_not_held_back():
    # asyncio sets TCP_NODELAY on accepted connections only where the listening socket's protocol says TCP; with
    # proto 0 every answer waited for the client's delayed ACK (40 ms a request)
    import socket

    from sceneloc.serve.server import listen_socket

    with listen_socket("127.0.0.1", 0) as sock:
        sock.listen()
        with socket.create_connection(sock.getsockname()) as client:
            conn, _ = sock.accept()
            with conn:
                assert conn.proto == socket.IPPROTO_TCP and client.proto in (0, socket.IPPROTO_TCP)

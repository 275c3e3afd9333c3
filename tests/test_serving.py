"""The policy server over a real loopback socket: exact actions, concurrency, and bad messages."""

import threading
import time

import msgpack
import numpy as np
import pytest
import torch
from conftest import small_policy

from bridgepolicy.policies import load_policy
from bridgepolicy.serving import PolicyClient, PolicyServer, ServerConfig, ServerError, pack, unpack


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "policy"
    small_policy("bridge").save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def server(checkpoint):
    srv = PolicyServer(load_policy(checkpoint), ServerConfig(port=0, max_message_bytes=200_000, max_batch=8))
    with srv:
        yield srv


def _url(server):
    return f"ws://127.0.0.1:{server.port}"


def _obs(seed=0, batch=None, n=64):
    rng = np.random.default_rng(seed)
    lead = () if batch is None else (batch,)
    return {
        "observation.state": rng.standard_normal((*lead, 2, 9)).astype(np.float32),
        "observation.point_cloud": rng.standard_normal((*lead, 2, n, 3)).astype(np.float32),
    }


def test_arrays_survive_pack_and_unpack_with_dtype_and_shape():
    msg = {"a": np.arange(12, dtype=np.float64).reshape(3, 4), "b": np.zeros((0, 2), np.float32), "n": 3}
    out = unpack(pack(msg))
    assert out["a"].dtype == np.float64 and out["a"].shape == (3, 4) and np.array_equal(out["a"], msg["a"])
    assert out["b"].shape == (0, 2) and out["n"] == 3


def test_served_actions_equal_the_policy_called_directly_with_the_same_seed(server, checkpoint):
    policy = load_policy(checkpoint)
    obs = _obs(seed=1)
    direct = policy.predict_action_chunk(
        {k: torch.from_numpy(v[None]) for k, v in obs.items()}, torch.Generator().manual_seed(7)
    )[0].numpy()
    lo, hi = server.action_low, server.action_high
    expected = np.clip(direct, lo, hi)
    with PolicyClient(_url(server)) as client:
        assert client.metadata["n_obs_steps"] == 2 and client.metadata["action_dim"] == 4
        reply = client.infer(obs, seed=7)
        again = client.infer(obs, seed=7)
        other = client.infer(obs, seed=8)
        raw = client.infer(obs, seed=7, clip=False)
    assert reply["action"].shape == (8, 4) and reply["action"].dtype == np.float32
    np.testing.assert_allclose(reply["action"], expected, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(reply["action"], again["action"])
    assert not np.allclose(reply["action"], other["action"])
    # clipping is reported: the count of values moved, and a warning when there are any
    n_out = int(np.count_nonzero((direct < lo) | (direct > hi)))
    assert reply["clipped"] == n_out
    assert ("warning" in reply) == (n_out > 0)
    np.testing.assert_allclose(raw["action"], direct, atol=1e-6)
    assert raw["clipped"] == 0
    assert reply["timing"]["infer_ms"] > 0 and reply["timing"]["total_ms"] >= reply["timing"]["infer_ms"]


def test_batched_requests_give_one_chunk_per_observation(server):
    with PolicyClient(_url(server)) as client:
        reply = client.infer(_obs(seed=2, batch=3), seed=0)
    assert reply["action"].shape == (3, 8, 4)


def test_concurrent_clients_lose_no_request(server):
    clients, per_client = 4, 6
    latencies, answered, failures = [], [], []

    def worker(k):
        try:
            with PolicyClient(_url(server)) as client:
                for i in range(per_client):
                    t0 = time.perf_counter()
                    reply = client.infer(_obs(seed=100 * k + i), seed=i)
                    latencies.append(((time.perf_counter() - t0) * 1e3, reply["timing"]["total_ms"]))
                    answered.append((k, reply["id"]))
                    assert reply["action"].shape == (8, 4)
        except Exception as e:  # collected and asserted below
            failures.append(repr(e))

    before = server.stats()["requests"]
    threads = [threading.Thread(target=worker, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert failures == []
    # every client got each of its request ids back, in order
    for k in range(clients):
        assert [i for c, i in answered if c == k] == list(range(per_client))
    seen, served = np.array(latencies).T
    print(f"{clients} clients x {per_client} requests: p50 {np.median(seen):.1f} ms at the client, "
          f"{np.median(served):.1f} ms in the server")
    # the server's own time of a request lies inside the time its client waited for the reply
    assert (served > 0).all() and (served < seen).all()
    with PolicyClient(_url(server)) as client:
        stats = client.stats()
    assert stats["requests"] - before == clients * per_client


@pytest.mark.parametrize(
    "make_message, expected",
    [
        (lambda o: pack({**o, "observation.state": o["observation.state"][:, :5]}), "must have shape"),
        (lambda o: pack({**o, "observation.point_cloud": np.full((2, 64, 3), np.nan, np.float32)}), "NaN or inf"),
        (lambda o: pack({"observation.state": o["observation.state"]}), "missing key"),
        (lambda o: pack({**o, "observation.state": o["observation.state"].astype(np.int32)}), "float32 or float64"),
        (lambda o: pack({**o, "pad": np.zeros(60_000, np.float32)}), "over the limit"),
        (lambda o: b"\xc1 this is not msgpack", "not valid msgpack"),
        (lambda o: pack({**o, "extra": 1}), "unknown keys"),
        (lambda o: pack([1, 2, 3]), "must be a msgpack map"),
        (lambda o: "a text frame", "binary msgpack"),
        (lambda o: pack({**o, "seed": -1}), "non-negative integer"),
        (lambda o: pack({**o, "observation.point_cloud": np.zeros((2, 65, 3), np.float32)}), "N<=64"),
        (lambda o: msgpack.packb({"observation.state": {b"__ndarray__": True, b"data": b"abc", b"dtype": "<f4",
                                                        b"shape": [2, 9]}}, use_bin_type=True), "malformed array"),
    ],
    ids=["wrong-shape", "nan", "missing-key", "wrong-dtype", "oversized", "not-msgpack", "unknown-key",
         "not-a-map", "text-frame", "bad-seed", "too-many-points", "truncated-array"],
)
def test_a_malformed_message_gets_a_clear_error_and_the_server_keeps_serving(server, make_message, expected):
    obs = _obs(seed=3)
    with PolicyClient(_url(server)) as client:
        reply = client.send_raw(make_message(obs))
        assert expected in reply["error"], reply
        # the same connection still serves a good request
        good = client.infer(obs, seed=0)
        assert good["action"].shape == (8, 4)


def test_the_client_raises_the_servers_error(server):
    with PolicyClient(_url(server)) as client:
        with pytest.raises(ServerError, match="must have shape"):
            client.infer({"observation.state": np.zeros((3, 9), np.float32),
                          "observation.point_cloud": np.zeros((2, 64, 3), np.float32)})


def test_a_sensor_glitch_gets_an_error_reply_naming_it_and_never_an_action(server):
    obs = _obs(seed=3)
    obs["observation.state"][1, 4] = 1e20
    with PolicyClient(_url(server)) as client:
        with pytest.raises(ServerError, match=r"'observation.state' channel 4 is 1e\+20, far outside the training range"):
            client.infer(obs, seed=0)
        assert client.infer(_obs(seed=3), seed=0)["action"].shape == (8, 4)  # and it keeps serving


def test_a_chunk_with_nan_is_never_sent():
    from bridgepolicy.serving.protocol import Request, action_reply

    chunk = np.zeros((1, 8, 4), np.float32)
    chunk[0, 2, 1] = np.nan
    request = Request(obs={}, seed=None, clip=True, batched=False, id=1, command=None)
    with pytest.raises(ValueError, match="1 NaN or inf action values; no action is sent"):
        action_reply(chunk, request, np.full(4, -1.0), np.full(4, 1.0), {})


def test_act_keeps_a_history_and_asks_for_a_chunk_every_n_action_steps(server, checkpoint):
    rng = np.random.default_rng(5)
    frames = [(rng.standard_normal(9).astype(np.float32), rng.standard_normal((64, 3)).astype(np.float32))
              for _ in range(5)]
    with PolicyClient(_url(server)) as client:
        before = client.stats()["requests"]
        actions = [client.act(s, pc, seed=0) for s, pc in frames]
        after = client.stats()["requests"]
    assert after - before == 2  # steps 0 and 4 (n_action_steps = 4)
    # the first chunk came from the first frame repeated as its history, as Policy.select_action does
    policy = load_policy(checkpoint)
    obs = {"observation.state": torch.from_numpy(np.stack([frames[0][0]] * 2)[None]),
           "observation.point_cloud": torch.from_numpy(np.stack([frames[0][1]] * 2)[None])}
    chunk = policy.predict_action_chunk(obs, torch.Generator().manual_seed(0))[0].numpy()
    chunk = np.clip(chunk, policy.normalizer.action_min.numpy(), policy.normalizer.action_max.numpy())
    np.testing.assert_allclose(np.stack(actions[:4]), chunk[1:5], atol=1e-6)


def test_act_refuses_a_bad_frame_before_sending_it_and_keeps_its_history(server):
    rng = np.random.default_rng(8)
    state, cloud = rng.standard_normal(9).astype(np.float32), rng.standard_normal((64, 3)).astype(np.float32)
    with PolicyClient(_url(server)) as client:
        before = client.stats()["requests"]
        first = client.act(state, cloud, seed=0)
        with pytest.raises(ValueError, match="NaN or inf"):
            client.act(np.full(9, np.nan, np.float32), cloud)
        with pytest.raises(ValueError, match="state_dim=9"):
            client.act(np.zeros(5, np.float32), cloud)
        assert client.stats()["requests"] - before == 1  # nothing was sent for the bad frames
        client.reset()
        np.testing.assert_array_equal(client.act(state, cloud, seed=0), first)


def test_warmup_runs_inferences_and_an_unfitted_policy_is_refused(checkpoint):
    srv = PolicyServer(load_policy(checkpoint), ServerConfig(port=0, warmup=2))
    assert len(srv.warmup()) == 2
    from bridgepolicy.policies import make_policy

    with pytest.raises(ValueError, match="not fitted"):
        PolicyServer(make_policy("bridge", n_points=64))


@pytest.mark.slow
@pytest.mark.parametrize("stop_signal", ["SIGINT", "SIGTERM"])
def test_the_serve_command_answers_on_its_port_and_stops_on_ctrl_c_or_sigterm(checkpoint, stop_signal):
    import signal
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "bridgepolicy.cli", "serve", str(checkpoint), "--port", str(port),
                             "--warmup", "2"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("serving"):
                break
        assert lines and lines[-1].startswith("serving bridge"), lines
        assert any(line.startswith("warmup: 2 inferences") for line in lines)
        with PolicyClient(f"ws://127.0.0.1:{port}") as client:
            reply = client.infer(_obs(seed=4), seed=3)
            assert reply["action"].shape == (8, 4) and reply["timing"]["queue_ms"] >= 0
    finally:
        proc.send_signal(getattr(signal, stop_signal))
        assert proc.wait(30) == 0


def test_a_second_ctrl_c_stops_a_server_stuck_in_an_inference_and_its_client_is_not_left_waiting(checkpoint):
    import os
    import signal

    from websockets.exceptions import ConnectionClosedOK

    srv = PolicyServer(load_policy(checkpoint), ServerConfig(port=0))
    entered = threading.Event()

    def stuck(obs, seed):  # an inference that would take a minute
        entered.set()
        time.sleep(60)

    srv.infer = stuck
    replies, errors = [], []

    def client(port):
        try:
            with PolicyClient(f"ws://127.0.0.1:{port}") as c:
                replies.append(c.infer(_obs(seed=1), seed=0))
        except Exception as e:
            errors.append(e)

    after_first = []

    def interrupt():
        entered.wait(30)
        os.kill(os.getpid(), signal.SIGINT)
        # the second signal only once the first one's handler has run: two SIGINTs that reach a busy main
        # thread before it runs Python again are one signal to it
        deadline = time.perf_counter() + 10
        while not srv.stopping and time.perf_counter() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        after_first.append((srv.stopping, srv.running))
        os.kill(os.getpid(), signal.SIGINT)

    threads = []
    previous = signal.getsignal(signal.SIGINT)

    def on_ready(port):
        threads.extend([threading.Thread(target=client, args=(port,)), threading.Thread(target=interrupt)])
        for t in threads:
            t.start()

    t0 = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        srv.serve_forever(on_ready=on_ready)
    assert time.perf_counter() - t0 < 30  # not the 60 s of the stuck inference
    assert after_first == [(True, True)]  # the first Ctrl-C only asked the loop to stop after the inference
    for t in threads:
        t.join(30)
    # the error reply, or the close that shutdown sends when it wins the race with that reply
    assert not replies and len(errors) == 1, errors
    e = errors[0]
    assert "shutting down" in str(e) if isinstance(e, ServerError) else isinstance(e, ConnectionClosedOK), e
    assert signal.getsignal(signal.SIGINT) is previous


def test_a_frame_past_the_hard_cap_closes_only_its_own_connection(server):
    from websockets.exceptions import ConnectionClosed

    with PolicyClient(_url(server)) as bystander, PolicyClient(_url(server)) as client:
        with pytest.raises(ConnectionClosed) as info:
            client.send_raw(b"\x00" * (4 * server.config.max_message_bytes + 2**20 + 1))
        assert info.value.rcvd.code == 1009  # message too big
        assert bystander.infer(_obs(seed=6), seed=0)["action"].shape == (8, 4)


def test_an_image_policy_is_served_images_and_gives_the_actions_it_gives_in_process(tmp_path):
    policy = small_policy("dp").eval()
    policy.save_pretrained(tmp_path / "dp")
    rng = np.random.default_rng(3)
    state = rng.standard_normal(9).astype(np.float32)
    image = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    srv = PolicyServer(load_policy(tmp_path / "dp"), ServerConfig(port=0, warmup=1))
    with srv, PolicyClient(_url(srv)) as client:
        assert client.metadata["observation_keys"] == ["observation.state", "observation.image"]
        assert client.metadata["image_size"] == [16, 16]
        with pytest.raises(ValueError, match="reads 'observation.image': pass it to act"):
            client.act(state)
        with pytest.raises(ValueError, match=r"the image must have shape \(16, 16, 3\), got \(8, 8, 3\)"):
            client.act(state, image=image[:8, :8])
        served = client.act(state, image=image, seed=0)
        reply = client.send_raw(pack({"observation.state": np.stack([state] * 2),
                                      "observation.point_cloud": np.zeros((2, 64, 3), np.float32)}))
        assert reply["error"] == ("missing key(s) ['observation.image']; this dp policy reads "
                                  "['observation.state', 'observation.image']")
    obs = {"observation.state": torch.from_numpy(np.stack([state] * 2)[None]),
           "observation.image": torch.from_numpy(np.stack([image] * 2)[None])}
    chunk = policy.predict_action_chunk(obs, torch.Generator().manual_seed(0))[0].numpy()
    chunk = np.clip(chunk, policy.normalizer.action_min.numpy(), policy.normalizer.action_max.numpy())
    np.testing.assert_allclose(served, chunk[1], atol=1e-6)

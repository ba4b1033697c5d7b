"""The policy server over loopback: openpi's protocol from a client written here against its facts,
bad requests, /healthz, several clients at once, the CLI, and `PolicyClient`.

The server runs in a thread of this process (`PolicyServer.running`, a free port) over a fake
policy with the `Policy` interface whose actions are a known function of the observation and
rng, so every test is fast and its expected answer exact. Every receive has a timeout.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request

import msgpack
import numpy as np
import pytest
from command_helpers import xla_flags
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from pointvla_jax.policy import BasePolicy
from pointvla_jax.policy.observation import example_observation
from pointvla_jax.serve.client import PolicyClient
from pointvla_jax.serve.msgpack_numpy import CodecError, packb, unpackb
from pointvla_jax.serve.observation import parse_camera_map
from pointvla_jax.serve.server import PolicyServer

TIMEOUT = 30.0
HORIZON, ACTION_DIM, STATE_DIM = 6, 14, 14


class FakePolicy:
    """The `Policy` interface: checks its observation like the real one, answers a known function of it."""

    metadata = {"cameras": {"top": [28, 28], "wrist": [28, 28]}, "state_dim": STATE_DIM, "action_dim": ACTION_DIM,
                "action_horizon": HORIZON, "point_cloud": None}

    def __init__(self):
        self.calls = []  # ("warmup", batch) / ("sample", prompt, rng or None)
        self.delay = 0.0
        self.fail_with = None
        self.returns = None  # a chunk to answer instead (a policy gone wrong)

    def warmup(self, batch_size=1):
        self.calls.append(("warmup", batch_size))

    def sample(self, observation, rng=None):
        self.calls.append(("sample", observation["prompt"], None if rng is None else tuple(np.asarray(rng).tolist())))
        if self.fail_with is not None:
            raise self.fail_with
        state = observation.get("state")
        if state is None:
            raise ValueError("observation key 'state' is missing")
        if state.shape != (STATE_DIM,) or not np.issubdtype(state.dtype, np.floating):
            raise ValueError(f"'state': expected float ({STATE_DIM},), got {state.dtype} {state.shape}")
        if not np.all(np.isfinite(state)):
            raise ValueError("'state' contains NaN or inf")
        time.sleep(self.delay)
        if self.returns is not None:
            return self.returns
        return expected_actions(observation["images"], state.astype(np.float32))

    def last_key(self):
        return self.calls[-1][2]


def expected_actions(images, state):
    """What FakePolicy answers: depends on every camera's pixels (in HWC) and the state (the rng it got is
    in `calls`)."""
    pixels = sum(float(np.asarray(images[c], np.float64)[..., 0].mean() + images[c][0, 0, 2]) for c in sorted(images))
    base = np.arange(HORIZON * ACTION_DIM, dtype=np.float32).reshape(HORIZON, ACTION_DIM)
    return (base + state[None, :] + np.float32(pixels)).astype(np.float32)


def pack_like_openpi(obj) -> bytes:
    """The protocol's msgpack-numpy encoding written independently of the package's codec (design §8)."""
    def default(value):
        if isinstance(value, np.ndarray):
            return {b"__ndarray__": True, b"data": value.tobytes(), b"dtype": value.dtype.str, b"shape": value.shape}
        if isinstance(value, np.generic):
            return {b"__npgeneric__": True, b"data": value.item(), b"dtype": value.dtype.str}
        raise TypeError(type(value))
    return msgpack.packb(obj, default=default, use_bin_type=True)


def unpack_like_openpi(payload: bytes):
    def hook(obj):
        if b"__ndarray__" in obj:
            return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
        if b"__npgeneric__" in obj:
            return np.dtype(obj[b"dtype"]).type(obj[b"data"])
        return obj
    return msgpack.unpackb(payload, object_hook=hook, raw=False)


def server_key(n, seed=0):
    """The key data the server uses for its n-th request without rng."""
    import jax

    return tuple(np.asarray(jax.random.fold_in(jax.random.PRNGKey(seed), n)).tolist())


def observation(seed=0, layout="hwc"):
    rng = np.random.default_rng(seed)
    images = {c: rng.integers(0, 256, (20, 24, 3), dtype=np.uint8) for c in ("top", "wrist")}
    state = rng.standard_normal(STATE_DIM).astype(np.float32)
    sent = images
    if layout == "chw":
        sent = {c: np.ascontiguousarray(np.moveaxis(i, -1, 0)) for c, i in images.items()}
    elif layout == "float":
        sent = {c: (i / np.float32(255.0)).astype(np.float32) for c, i in images.items()}
    return {"state": state, "images": sent, "prompt": "lift the box"}, images


@pytest.fixture(scope="module")
def served():
    policy = FakePolicy()
    server = PolicyServer(policy, camera_map={"cam_high": "top", "cam_left_wrist": "wrist", "cam_low": ""},
                          default_prompt="do the task")
    with server.running() as url:
        yield dict(policy=policy, server=server, url=url, http=url.replace("ws://", "http://"))


@pytest.fixture(autouse=True)
def fresh_policy_settings(served):
    served["policy"].delay, served["policy"].fail_with, served["policy"].returns = 0.0, None, None


def open_connection(url):
    connection = connect(url, compression=None, max_size=None, open_timeout=TIMEOUT, legacy=True)
    metadata = unpack_like_openpi(connection.recv(timeout=TIMEOUT))
    return connection, metadata


def ask(connection, obs):
    connection.send(pack_like_openpi(obs))
    reply = connection.recv(timeout=TIMEOUT)
    assert isinstance(reply, bytes), reply
    return unpack_like_openpi(reply)


def expect_refusal(url, payload, *words):
    """Sends `payload` (bytes or str); the server must answer a text frame with `words`, then close 1011."""
    connection, _ = open_connection(url)
    with connection:
        connection.send(payload)
        text = connection.recv(timeout=TIMEOUT)
        assert isinstance(text, str), "expected a text frame"
        for word in words:
            assert word in text, (word, text)
        with pytest.raises(ConnectionClosed):
            connection.recv(timeout=TIMEOUT)
        assert connection.close_code == 1011
    return text


def test_codec_round_trip_and_read_only_views():
    values = {"f": np.arange(6, dtype=np.float32).reshape(2, 3), "u8": np.zeros((2, 1, 3), np.uint8),
              "b": np.array([True, False]), "i64": np.array([-1, 2 ** 40]), "e": np.zeros((0, 4), np.float16),
              "strided": np.arange(10.0)[::3], "s": np.float32(1.5), "i": np.int16(-3), "text": "x", "n": None,
              "nested": [{"a": np.ones(2, np.float64)}]}
    decoded = unpackb(packb(values))
    for key in ("f", "u8", "b", "i64", "e", "strided"):
        np.testing.assert_array_equal(decoded[key], values[key])
        assert decoded[key].dtype == values[key].dtype and not decoded[key].flags.writeable
    assert decoded["s"] == np.float32(1.5) and decoded["s"].dtype == np.float32 and decoded["i"].dtype == np.int16
    assert decoded["text"] == "x" and decoded["n"] is None
    np.testing.assert_array_equal(decoded["nested"][0]["a"], np.ones(2))
    # Interoperates with the protocol's encoding written independently.
    np.testing.assert_array_equal(unpackb(pack_like_openpi(values))["f"], values["f"])
    np.testing.assert_array_equal(unpack_like_openpi(packb(values))["i64"], values["i64"])


@pytest.mark.parametrize("value", [np.zeros(2, np.complex64), np.array([object()], dtype=object),
                                   np.zeros(2, dtype=[("a", "<f4")])])
def test_codec_refuses_complex_object_and_structured(value):
    with pytest.raises(CodecError, match="refused"):
        packb({"x": value})


@pytest.mark.parametrize("tampered, words", [
    ({b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]}, "needs 8 bytes"),
    ({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "<c8", b"shape": [1]}, "refused"),
    ({b"__ndarray__": True, b"data": b"", b"dtype": "nonsense", b"shape": [0]}, "unknown dtype"),
    ({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}, "non-negative"),
])
def test_codec_refuses_malformed_arrays(tampered, words):
    with pytest.raises(CodecError, match=words):
        unpackb(msgpack.packb({"x": tampered}, use_bin_type=True))
    with pytest.raises(CodecError, match="not valid msgpack"):
        unpackb(b"\xc1 definitely not msgpack")


def test_metadata_on_connect_then_round_trip(served):
    connection, metadata = open_connection(served["url"])
    with connection:
        for key, value in FakePolicy.metadata.items():
            assert metadata[key] == value
        assert metadata["client_cameras"] == {"top": "top", "wrist": "wrist", "cam_high": "top",
                                              "cam_left_wrist": "wrist", "cam_low": ""}
        obs, images = observation(1)
        first = ask(connection, obs)
        assert first["actions"].dtype == np.float32 and first["actions"].shape == (HORIZON, ACTION_DIM)
        np.testing.assert_array_equal(first["actions"], expected_actions(images, obs["state"]))
        assert set(first["server_timing"]) == {"infer_ms", "queue_ms"}
        second = ask(connection, observation(2)[0])
        assert set(second["server_timing"]) == {"infer_ms", "queue_ms", "prev_total_ms"}
        assert second["server_timing"]["prev_total_ms"] >= first["server_timing"]["infer_ms"]


def test_compiled_before_the_first_request(served):
    calls = served["policy"].calls
    # One example request through the adapter and the server's key, before any client; no second pass.
    assert calls[0] == ("sample", "do the task", server_key(0))
    assert not [c for c in calls if c[0] == "warmup"]


@pytest.mark.parametrize("layout", ["chw", "float"])
def test_chw_and_float_images_reach_the_policy_as_uint8_hwc(served, layout):
    obs, images = observation(3, layout)
    connection, _ = open_connection(served["url"])
    with connection:
        np.testing.assert_array_equal(ask(connection, obs)["actions"], expected_actions(images, obs["state"]))


def test_openpi_camera_names_default_prompt_and_rng(served):
    obs, images = observation(4, "chw")
    openpi_obs = {"state": obs["state"], "images": {"cam_high": obs["images"]["top"],
                                                    "cam_left_wrist": obs["images"]["wrist"],
                                                    "cam_low": np.zeros((3, 8, 8), np.uint8)}}
    rng = np.array([7, 11], np.uint32)
    connection, _ = open_connection(served["url"])
    with connection:
        reply = ask(connection, {**openpi_obs, "rng": rng})
    np.testing.assert_array_equal(reply["actions"], expected_actions(images, obs["state"]))
    assert served["policy"].calls[-1] == ("sample", "do the task", (7, 11))


def test_requests_without_rng_get_the_servers_key_sequence():
    policy = FakePolicy()
    with PolicyServer(policy, seed=5).running() as url:
        connection, _ = open_connection(url)
        with connection:
            for _ in range(2):
                ask(connection, observation(12)[0])
            ask(connection, {**observation(12)[0], "rng": np.array([1, 2], np.uint32)})
            ask(connection, observation(12)[0])
    # warm-up's key is not taken from the sequence; an explicit rng does not advance it.
    assert [c[2] for c in policy.calls if c[0] == "sample"] == [server_key(0, 5), server_key(0, 5), server_key(1, 5),
                                                                (1, 2), server_key(2, 5)]


def valid(**changes):
    obs = observation(5)[0]
    obs.update(changes)
    return {k: v for k, v in obs.items() if v is not None}


BAD_REQUESTS = {
    "not msgpack": (b"\xc1\xc1 not msgpack", ["not valid msgpack"]),
    "text frame": ("hello", ["binary"]),
    "not a map": (pack_like_openpi([1, 2]), ["map"]),
    "missing state": (pack_like_openpi(valid(state=None)), ["'state'", "missing"]),
    "missing images": (pack_like_openpi(valid(images=None)), ["'images'", "missing"]),
    "wrong state shape": (pack_like_openpi(valid(state=np.zeros(3, np.float32))), ["'state'", "(3,)"]),
    "wrong state dtype": (pack_like_openpi(valid(state=np.zeros(14, np.int8) > 0)), ["'state'", "bool"]),
    "NaN state": (pack_like_openpi(valid(state=np.full(14, np.nan, np.float32))), ["'state'", "NaN"]),
    "unknown camera": (pack_like_openpi(valid(images={"side": np.zeros((4, 4, 3), np.uint8)})),
                       ["unknown camera", "'side'"]),
    "missing camera": (pack_like_openpi(valid(images={"top": np.zeros((4, 4, 3), np.uint8)})), ["'wrist'"]),
    "bad image shape": (pack_like_openpi(valid(images={"top": np.zeros((4, 4), np.uint8),
                                                       "wrist": np.zeros((4, 4, 3), np.uint8)})), ["'top'", "shape"]),
    "float image out of range": (pack_like_openpi(valid(images={"top": np.full((4, 4, 3), 2.0, np.float32),
                                                                "wrist": np.zeros((4, 4, 3), np.uint8)})), ["[0, 1]"]),
    "empty image": (pack_like_openpi(valid(images={"top": np.zeros((0, 56, 3), np.uint8),
                                                   "wrist": np.zeros((4, 4, 3), np.uint8)})), ["'top'", "empty"]),
    "NaN image": (pack_like_openpi(valid(images={"top": np.full((4, 4, 3), np.nan, np.float32),
                                                 "wrist": np.zeros((4, 4, 3), np.uint8)})), ["'top'", "NaN"]),
    "unknown key": (pack_like_openpi(valid(stat=np.zeros(14, np.float32))), ["'stat'"]),
    "bad rng": (pack_like_openpi(valid(rng=np.zeros(3, np.int64))), ["'rng'"]),
    "bad prompt": (pack_like_openpi(valid(prompt=3)), ["'prompt'"]),
}


@pytest.mark.parametrize("name", sorted(BAD_REQUESTS))
def test_bad_request_is_named_then_closed_and_the_server_serves_on(served, name):
    payload, words = BAD_REQUESTS[name]
    bystander, _ = open_connection(served["url"])  # an unrelated client, connected throughout
    with bystander:
        text = expect_refusal(served["url"], payload, "bad request", *words)
        assert "Traceback" not in text
        obs, images = observation(6)
        np.testing.assert_array_equal(ask(bystander, obs)["actions"], expected_actions(images, obs["state"]))
    fresh, _ = open_connection(served["url"])
    with fresh:
        assert ask(fresh, observation(7)[0])["actions"].shape == (HORIZON, ACTION_DIM)


def test_internal_error_is_reported_and_the_server_serves_on(served):
    served["policy"].fail_with = RuntimeError("device lost")
    expect_refusal(served["url"], pack_like_openpi(observation(8)[0]), "internal server error", "device lost")
    served["policy"].fail_with = None
    connection, _ = open_connection(served["url"])
    with connection:
        assert ask(connection, observation(9)[0])["actions"].shape == (HORIZON, ACTION_DIM)


def test_a_non_finite_chunk_is_never_sent(served):
    """Issue 37: whatever the policy returns, a NaN or inf action never reaches the client."""
    chunk = np.zeros((HORIZON, ACTION_DIM), np.float32)
    chunk[3, 5] = np.nan
    served["policy"].returns = chunk
    text = expect_refusal(served["url"], pack_like_openpi(observation(8)[0]), "bad request",
                          "FakePolicy's action chunk (6, 14) has 1 NaN or inf values of 84 and was not returned")
    assert "Traceback" not in text


def test_healthz_answers_while_a_request_is_being_served(served):
    with urllib.request.urlopen(served["http"] + "/healthz", timeout=TIMEOUT) as response:
        assert response.status == 200 and response.read().strip() == b"OK"
    served["policy"].delay = 1.0
    connection, _ = open_connection(served["url"])
    with connection:
        connection.send(pack_like_openpi(observation(10)[0]))
        time.sleep(0.2)  # the worker is now inside the 1 s sample
        started = time.monotonic()
        with urllib.request.urlopen(served["http"] + "/healthz", timeout=TIMEOUT) as response:
            assert response.status == 200
        other, metadata = open_connection(served["url"])  # a new connection's handshake and metadata, too
        other.close()
        assert time.monotonic() - started < 0.8 and metadata["action_horizon"] == HORIZON
        assert isinstance(connection.recv(timeout=TIMEOUT), bytes)


def test_two_clients_at_once_are_both_served_in_turn(served):
    served["policy"].delay = 0.3
    replies, errors = {}, []

    def client(index):
        try:
            connection, _ = open_connection(served["url"])
            with connection:
                obs, images = observation(20 + index)
                replies[index] = [(ask(connection, obs), expected_actions(images, obs["state"])) for _ in range(2)]
        except Exception as error:  # reported by the main thread
            errors.append(error)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=TIMEOUT)
    assert not errors and sorted(replies) == [0, 1]
    for pairs in replies.values():
        for reply, expected in pairs:
            np.testing.assert_array_equal(reply["actions"], expected)
    waits = [reply["server_timing"]["queue_ms"] for pairs in replies.values() for reply, _ in pairs]
    assert max(waits) > 100  # one request waited for the other's 300 ms: queued, not lost or blocked


def test_policy_client_has_the_policy_interface(served):
    obs, images = observation(11)
    import jax

    key = jax.random.PRNGKey(3)
    with PolicyClient(served["url"]) as client:
        assert isinstance(client, BasePolicy)  # the protocol the in-process Policy follows too
        assert client.metadata["cameras"] == FakePolicy.metadata["cameras"]
        client.warmup()
        np.testing.assert_array_equal(client.sample(obs, rng=key), expected_actions(images, obs["state"]))
        assert served["policy"].last_key() == tuple(np.asarray(key).tolist())
        batch = client.sample_batch([obs, obs], rng=key)
        assert batch.shape == (2, HORIZON, ACTION_DIM)
        np.testing.assert_array_equal(batch[1], expected_actions(images, obs["state"]))
        assert served["policy"].last_key() == tuple(np.asarray(jax.random.fold_in(key, 1)).tolist())
        with pytest.raises(RuntimeError, match="'state'"):
            client.sample(valid(state=np.zeros(2, np.float32)))
        np.testing.assert_array_equal(client.sample(obs), expected_actions(images, obs["state"]))  # reconnected


def test_camera_map_flag_and_errors():
    assert parse_camera_map("cam_high=top, cam_low=") == {"cam_high": "top", "cam_low": ""}
    with pytest.raises(ValueError, match="CLIENT_CAMERA=POLICY_CAMERA"):
        parse_camera_map("cam_high")
    with pytest.raises(ValueError, match="policy camera"):
        PolicyServer(FakePolicy(), camera_map={"cam_high": "front"})


def test_cli_empty_point_cloud_and_calibration_flags_reach_the_policy(monkeypatch):
    from pointvla_jax.cli import serve as serve_cli
    from pointvla_jax.policy import Policy

    seen = {}

    def load(directory, **options):
        seen.update(options, directory=directory)
        raise ValueError("stopped before loading")

    import pointvla_jax.serve.server as server_module

    monkeypatch.setattr(serve_cli, "enable_compilation_cache", lambda: None)  # not this test process's cache
    monkeypatch.setattr(server_module, "bind_socket", lambda host, port: None)  # no port taken
    monkeypatch.setattr(Policy, "load", load)
    with pytest.raises(SystemExit, match="stopped before loading"):
        serve_cli.main(["--checkpoint", "EXPORT", "--port", "0", "--empty_point_cloud", "no_points",
                        "--calibration", "calibration.json"])
    assert seen["directory"] == "EXPORT" and seen["empty_point_cloud"] == "no_points"
    assert seen["calibration"] == "calibration.json"
    assert serve_cli.parse_args(["--checkpoint", "EXPORT"]).empty_point_cloud == "error"
    with pytest.raises(SystemExit):
        serve_cli.parse_args(["--checkpoint", "EXPORT", "--empty_point_cloud", "skip"])


# --- a real (random-init, train-free) tiny export -------------------------------------------------------------

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(REPO, "configs", "tiny.py")


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    from policy_helpers import write_random_export

    from configs import tiny
    from pointvla_jax.policy import Policy

    directory = write_random_export(tiny.get_config(), str(tmp_path_factory.mktemp("serve_export") / "export"))
    return dict(dir=directory, policy=Policy.load(directory, reasoning=False), root=tmp_path_factory.mktemp("runs"))


def test_real_policy_through_the_server_equals_in_process(real):
    import types

    import jax

    from pointvla_jax.eval.policy import VLAPolicy

    policy = real["policy"]
    obs = example_observation(policy.metadata, seed=1, prompt="lift the red box")
    key = jax.random.PRNGKey(4)
    expected = policy.sample(obs, rng=key)
    with PolicyServer(policy, camera_map={"cam_high": "top"}).running() as url, PolicyClient(url) as client:
        assert client.metadata["point_cloud"] == policy.metadata["point_cloud"] and client.use_points
        np.testing.assert_array_equal(client.sample(obs, rng=key), expected)
        openpi_style = dict(obs, images={"cam_high": np.moveaxis(obs["images"]["top"], -1, 0),
                                         "wrist": obs["images"]["wrist"] / np.float32(255)})
        np.testing.assert_array_equal(client.sample(openpi_style, rng=key), expected)
        # The closed-loop adapter over the client repeats the in-process one, query by query.
        cameras = {c: c for c in policy.metadata["cameras"]}
        local, remote = VLAPolicy(policy, cameras), VLAPolicy(client, cameras)
        sim_obs = types.SimpleNamespace(images=obs["images"], state=obs["state"], instruction=obs["prompt"],
                                        point_cloud=obs["point_cloud"], point_mask=None)
        for adapter in (local, remote):
            adapter.reset(900_000)
        for _ in range(2):
            np.testing.assert_array_equal(remote.act(sim_obs), local.act(sim_obs))
        # The "rtc" execution's query: the guidance travels in the request's `realtime` field.
        from pointvla_jax.models.sampling import RealtimeChunking

        horizon = policy.metadata["action_horizon"]
        realtime = RealtimeChunking(expected[3:], 3, horizon - 3, 5.0)
        np.testing.assert_array_equal(remote.act(sim_obs, realtime=realtime), local.act(sim_obs, realtime=realtime))
        with pytest.raises(RuntimeError, match="point_cloud"):
            client.sample({k: v for k, v in obs.items() if k != "point_cloud"})


def test_raw_depth_through_the_server_equals_in_process(real):
    import dataclasses

    import jax

    from pointvla_jax.policy import Policy

    policy = real["policy"]
    # A 40x32 overhead camera 1 m above the table (OpenCV axes), raw uint16 millimetres: the export's description.
    camera = {"width": 40, "height": 32, "fx": 30.0, "fy": 30.0, "cx": 19.5, "cy": 15.5,
              "distortion": {"model": "brown_conrady", "coeffs": [0.05, -0.02, 0.001, -0.001, 0.0]},
              "depth_scale": 0.001, "min_depth": 0.1, "max_depth": 3.0, "convention": "opencv",
              "extrinsics": [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1], [0, 0, 0, 1]]}
    points = dataclasses.replace(policy.spec.point_cloud,
                                 depth={"cameras": {"overhead": camera}, "self_filter": None, "voxel_size": 0.0})
    rgbd = Policy(policy.model, policy.params, policy.statistics, policy.processor_dir,
                  dataclasses.replace(policy.spec, point_cloud=points), reasoning=False, processor=policy.processor)
    frame = np.full((32, 40), 1000, np.uint16)
    frame[10:20, 12:28] = 850  # a 15 cm box on the table
    obs = {k: v for k, v in example_observation(rgbd.metadata, seed=2).items() if k != "point_cloud"}
    obs["depth"] = {"overhead": frame}
    key = jax.random.PRNGKey(7)
    expected = rgbd.sample(obs, rng=key)
    with PolicyServer(rgbd).running() as url, PolicyClient(url) as client:
        assert client.metadata["point_cloud"]["depth_cameras"] == {"overhead": [32, 40]}
        np.testing.assert_array_equal(client.sample(obs, rng=key), expected)
        with pytest.raises(RuntimeError, match=r"'depth' must be a map"):
            client.sample(dict(obs, depth=frame))
        with pytest.raises(RuntimeError, match=r"unknown \['side'\]"):
            client.sample(dict(obs, depth={"overhead": frame, "side": frame}))


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.mark.e2e
def test_cli_server_and_eval_through_it_give_the_in_process_numbers(real):
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": REPO}
    env["XLA_FLAGS"] = xla_flags()
    port = free_port()
    log_path = real["root"] / "server.log"
    with open(log_path, "w") as log:
        server = subprocess.Popen([sys.executable, "-m", "pointvla_jax.serve", "--checkpoint", real["dir"], "--port",
                                   str(port), "--host", "127.0.0.1", "--reasoning", "false"],
                                  stdout=log, stderr=subprocess.STDOUT, env=env, cwd=REPO)
    try:
        deadline = time.monotonic() + 300
        while True:
            assert server.poll() is None, log_path.read_text()[-3000:]
            assert time.monotonic() < deadline, "server did not answer /healthz in 300 s"
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as response:
                    if response.status == 200:
                        break
            except OSError:
                time.sleep(0.5)
        results = {}
        for name, extra in (("local", []), ("served", [f"--config.eval.policy_server=ws://127.0.0.1:{port}"])):
            out = real["root"] / name
            run = subprocess.run([sys.executable, "eval.py", "--config", TINY, f"--config.checkpoint={real['dir']}",
                                  "--config.num_episodes=1", f"--config.output_dir={out}",
                                  "--config.eval.reasoning=false", "--config.eval.sim.tasks=('transfer_cube',)",
                                  "--config.eval.sim.max_steps=6", "--config.eval.sim.execute_steps=3", *extra],
                                 capture_output=True, text=True, env=env, cwd=REPO, timeout=600)
            assert run.returncode == 0, run.stderr[-4000:]
            results[name] = json.loads((out / "sim.json").read_text())
        assert results["served"]["policy_server"] == f"ws://127.0.0.1:{port}"
        assert results["served"]["scenes"] == results["local"]["scenes"]
        assert results["served"]["scenes"]["transfer_cube/standard"]["episodes"][0]["num_queries"] == 2
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=60)
    assert "stopped after 2 requests" in log_path.read_text()


def test_eval_policy_server_key_is_checked(real):
    from configs import tiny
    from pointvla_jax.eval.config import validate_eval_config
    from pointvla_jax.eval.policy import policy_for_eval

    config = tiny.get_config()
    config.eval.policy_server = "localhost:8000"
    with pytest.raises(ValueError, match="expected ws://HOST:PORT"):
        validate_eval_config(config)
    config.eval.policy_server, config.eval.mode = "ws://localhost:8000", "offline"
    with pytest.raises(ValueError, match="only the closed loop"):
        validate_eval_config(config)
    config.eval.mode = "sim"
    validate_eval_config(config)  # no checkpoint needed: the server has it
    with PolicyServer(real["policy"]).running() as url:  # serves without reasoning
        config.eval.policy_server, config.eval.reasoning = url, True
        with pytest.raises(ValueError, match="--reasoning true"):
            policy_for_eval(config)
        config.eval.reasoning = False
        with policy_for_eval(config) as client:
            assert client.metadata["cameras"] == real["policy"].metadata["cameras"]


@pytest.mark.e2e
def test_cli_refuses_a_missing_checkpoint_in_one_line_after_enabling_the_compilation_cache(tmp_path):
    cache = tmp_path / "jax_cache"
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": REPO, "POINTVLA_JAX_CACHE_DIR": str(cache)}
    run = subprocess.run([sys.executable, "-m", "pointvla_jax.serve", "--checkpoint", str(tmp_path / "missing"),
                          "--port", "0"], capture_output=True, text=True, env=env, cwd=REPO, timeout=300)
    assert run.returncode == 1 and "Traceback" not in run.stderr
    assert "python -m pointvla_jax.serve:" in run.stderr and "missing" in run.stderr
    assert cache.is_dir(), "the server did not turn on the persistent compilation cache"


@pytest.mark.e2e
def test_cli_names_an_unusable_cache_folder_in_one_line(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": REPO, "POINTVLA_JAX_CACHE_DIR": str(blocker / "cache")}
    run = subprocess.run([sys.executable, "-m", "pointvla_jax.serve", "--checkpoint", str(tmp_path)],
                         capture_output=True, text=True, env=env, cwd=REPO, timeout=300)
    assert run.returncode == 1 and "Traceback" not in run.stderr
    assert "cannot be created" in run.stderr and "POINTVLA_JAX_CACHE_DIR" in run.stderr


@pytest.mark.e2e
def test_cli_port_in_use_is_one_line_before_the_policy_loads(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": REPO, "POINTVLA_JAX_CACHE_DIR": str(tmp_path)}
        # The checkpoint is missing too: the port is checked first, before anything is loaded.
        run = subprocess.run([sys.executable, "-m", "pointvla_jax.serve", "--checkpoint", str(tmp_path / "missing"),
                              "--host", "127.0.0.1", "--port", str(port)],
                             capture_output=True, text=True, env=env, cwd=REPO, timeout=300)
    assert run.returncode == 1 and "Traceback" not in run.stderr
    assert f"cannot listen on 127.0.0.1:{port}" in run.stderr and "--port" in run.stderr


def test_a_frame_over_the_limit_closes_with_code_1009_naming_the_limit():
    server = PolicyServer(FakePolicy(), camera_map={"cam_high": "top", "cam_left_wrist": "wrist", "cam_low": ""},
                          max_frame_bytes=4096)
    with server.running() as url:
        connection, _ = open_connection(url)
        with connection:
            connection.send(b"\0" * 5000)
            with pytest.raises(ConnectionClosed) as closed:
                connection.recv(timeout=TIMEOUT)
        assert closed.value.rcvd.code == 1009 and "4096" in closed.value.rcvd.reason
        small, _ = open_connection(url)  # the server serves on
        with small:
            assert ask(small, observation(9)[0])["actions"].shape == (HORIZON, ACTION_DIM)

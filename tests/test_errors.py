"""Every command ends a failure with one line that names the file or value at fault, and exit code 2;
``--debug`` shows the traceback instead."""

import socket

import pytest
from conftest import small_policy

from bridgepolicy.cli import main
from bridgepolicy.policies import load_policy


@pytest.fixture
def checkpoint(tmp_path):
    path = tmp_path / "policy"
    small_policy("bridge").save_pretrained(path)
    return path


def test_truncated_weights_are_named(checkpoint, capsys):
    weights = checkpoint / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:4096])
    with pytest.raises(ValueError, match=r"model.safetensors cannot be read \(.*\): the file is damaged or incomplete"):
        load_policy(checkpoint)
    assert main(["serve", str(checkpoint), "--warmup", "0", "--port", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "model.safetensors cannot be read" in err[0]


def test_a_config_that_is_not_json_is_named_with_the_place(checkpoint, capsys):
    (checkpoint / "config.json").write_text('{"type": "bridge",\n "horizon": 8,,\n}')
    assert main(["serve", str(checkpoint), "--warmup", "0", "--port", "0"]) == 2
    assert capsys.readouterr().err.strip() == (
        f"bridgepolicy serve: error: {checkpoint / 'config.json'} is not valid JSON: Expecting property name enclosed "
        "in double quotes at line 2, column 15")


def test_a_device_this_torch_cannot_use_is_refused_before_loading(checkpoint, capsys):
    assert main(["serve", str(checkpoint), "--device", "cuda", "--warmup", "0"]) == 2
    assert "device='cuda', but this torch (2.13.0+cpu) sees no CUDA device: use device=cpu" in capsys.readouterr().err
    assert main(["serve", str(checkpoint), "--device", "tpu", "--warmup", "0"]) == 2
    assert "device must be cpu, cuda, cuda:N or auto, got 'tpu'" in capsys.readouterr().err


def test_a_port_in_use_is_one_line_and_debug_shows_the_traceback(checkpoint, capsys):
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    port = taken.getsockname()[1]
    try:
        assert main(["serve", str(checkpoint), "--warmup", "0", "--port", str(port)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith(f"bridgepolicy serve: error: [Errno 98] cannot listen on 127.0.0.1:{port}: ")
        assert "address already in use" in err[-1].lower()
        with pytest.raises(OSError, match="(?i)address already in use"):
            main(["--debug", "serve", str(checkpoint), "--warmup", "0", "--port", str(port)])
    finally:
        taken.close()

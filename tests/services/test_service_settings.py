"""Settings come from QSGRPO_* variables, lazily; defaults keep the API on loopback."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from services.settings import Settings


def test_defaults_bind_loopback_with_auth_off(tmp_path):
    settings = Settings.from_env({})
    assert (settings.host, settings.port, settings.api_token) == ("127.0.0.1", 8000, None)
    assert settings.data_root == Path("data").resolve() and settings.launcher == "ray"
    assert Settings.from_env({"QSGRPO_API_TOKEN": ""}).api_token is None


def test_values_are_parsed_and_round_trip_through_the_environment(tmp_path):
    env = {"QSGRPO_API_TOKEN": "s3cret", "QSGRPO_PORT": "9001", "QSGRPO_DATA_ROOT": str(tmp_path / "d" / ".."),
           "QSGRPO_MAX_BODY_BYTES": "2048", "UNRELATED": "x"}
    settings = Settings.from_env(env)
    assert settings.api_token.get_secret_value() == "s3cret" and "s3cret" not in repr(settings)
    assert settings.port == 9001 and settings.data_root == tmp_path and settings.max_body_bytes == 2048
    assert Settings.from_env(settings.to_env()) == settings


@pytest.mark.parametrize("name, value", [("QSGRPO_PORT", "0"), ("QSGRPO_LAUNCHER", "docker"),
                                         ("QSGRPO_TRAINING_ENTRY", "os.system('x')"),
                                         ("QSGRPO_MAX_BODY_BYTES", "10")])
def test_bad_values_are_refused(name, value):
    with pytest.raises(ValidationError) as info:
        Settings.from_env({name: value})
    assert info.value.errors()[0]["loc"] == (name.removeprefix("QSGRPO_").lower(),)


@pytest.mark.parametrize("token", ["pässwort", "two words", "tab\tbed", "日本"])
def test_an_api_token_a_header_cannot_carry_byte_for_byte_is_refused_at_start_unechoed(token):
    """Found by review: a token with a character outside visible ASCII matched no request, since the
    middleware compares the header's bytes and FastAPI its Latin-1 text (every route a 401)."""
    with pytest.raises(ValidationError) as info:
        Settings.from_env({"QSGRPO_API_TOKEN": token})
    assert info.value.errors()[0]["loc"] == ("api_token",) and "visible ASCII" in str(info.value)
    assert token not in str(info.value)
    visible = "".join(map(chr, range(33, 127)))
    assert Settings.from_env({"QSGRPO_API_TOKEN": visible}).api_token.get_secret_value() == visible


def test_the_queued_grace_must_outlast_a_ray_submission():
    """A queued job unknown to the cluster may be a submission still on its way for up to
    ray_timeout_s; a grace no longer than that would fail it."""
    assert Settings.from_env({}).queued_grace_s == 120.0
    with pytest.raises(ValidationError, match=r"queued_grace_s \(10\) must exceed ray_timeout_s \(10\)"):
        Settings.from_env({"QSGRPO_QUEUED_GRACE_S": "10"})
    assert Settings.from_env({"QSGRPO_QUEUED_GRACE_S": "3", "QSGRPO_RAY_TIMEOUT_S": "1"}).queued_grace_s == 3.0


def test_nothing_is_read_at_import_or_app_creation():
    code = "import services.app as a, services.routes, services.driver; a.create_app(); print('ok')"
    env = {"QSGRPO_PORT": "not-a-port", "PATH": "/usr/bin"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60,
                         cwd=Path(__file__).resolve().parents[2])
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


@pytest.mark.parametrize("url", ["redis://:pw9/cd@redis:6379/0", "redis://:pw9#cd@redis:6379/0", "http://redis:6379"])
def test_an_unparsable_redis_url_is_refused_at_start_without_echoing_its_password(url):
    with pytest.raises(ValidationError) as info:
        Settings.from_env({"QSGRPO_REDIS_URL": url})
    assert info.value.errors()[0]["loc"] == ("redis_url",)
    assert "pw9" not in str(info.value) and url not in str(info.value)  # not even the piece before the '/'
    assert "percent-encode" in str(info.value)
    assert Settings.from_env({"QSGRPO_REDIS_URL": "redis://:ab%2Fcd@redis:6379/0"}).redis_url.endswith("@redis:6379/0")


def test_an_at_sign_or_colon_in_the_password_parses_as_part_of_it():
    """deploy/README: only `/` and `#` unencoded in compose's pasted password stop the API; redis-py
    splits the host off at the last `@` and the password off at the first `:`."""
    from redis.connection import parse_url

    for password in ("ab@cd", "ab:cd"):
        url = Settings.from_env({"QSGRPO_REDIS_URL": f"redis://:{password}@redis:6379/0"}).redis_url
        assert {k: parse_url(url)[k] for k in ("password", "host", "port")} == {"password": password, "host": "redis",
                                                                               "port": 6379}


def test_a_local_driver_gets_the_settings_it_needs_but_not_the_api_token(monkeypatch):
    from services.launcher import driver_env, subprocess_env

    monkeypatch.setenv("QSGRPO_API_TOKEN", "s3cret")
    settings = Settings.from_env({"QSGRPO_API_TOKEN": "s3cret", "QSGRPO_REDIS_URL": "redis://127.0.0.1:7000/0"})
    env = subprocess_env(driver_env(settings))
    assert "s3cret" not in env.values() and env["QSGRPO_REDIS_URL"] == "redis://127.0.0.1:7000/0"
    assert env["PATH"] == os.environ["PATH"]  # the rest of the environment is kept


def test_the_documented_defaults_and_from_env_of_a_mapping_reads_only_that_mapping(monkeypatch):
    """The module docstring's table; `from_env` builds from any mapping given (an empty one too), the
    process environment only when none is given; `to_env` without a token leaves it out, so the
    settings it rebuilds keep auth off."""
    s = Settings.from_env({})
    assert (s.redis_url, s.redis_prefix, s.ray_address, s.ray_timeout_s, s.queued_grace_s, s.max_body_bytes,
            s.launcher, s.training_entry) == ("redis://127.0.0.1:6379/0", "qsgrpo", "http://127.0.0.1:8265", 10.0,
                                              120.0, 65536, "ray", "qsgrpo.run:run_training")
    monkeypatch.setenv("QSGRPO_PORT", "9999")
    assert Settings.from_env({}).port == 8000 and Settings.from_env().port == 9999
    assert "QSGRPO_API_TOKEN" not in s.to_env() and Settings.from_env(s.to_env()) == s

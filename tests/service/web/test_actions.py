"""The page's actions (trigger, teach, recipe load): off unless the config turns them on, and then only
with the token; the read-only views and /metrics need none.  A real daemon and its aiohttp server."""

import asyncio

import aiohttp
import pytest
from bundle_support import make_bundle
from daemon_support import factory, port_of, running, wait_until, write_config

from service.core.config_schema import ConfigError
from service.modbus.client import PlcClient
from service.modbus.registers import Status

TOKEN = "s3cret-token-for-the-cell"


def _config(tmp_path, **web):
    recipes = [{"number": n, "bundle": str(make_bundle(tmp_path / f"p{n}.pinb", part_id=f"part{n}"))} for n in (1, 2)]
    return write_config(tmp_path, {"recipes": recipes, "startup_recipe": 1, "web": web})


async def _post(session, base, action, token=None, json=None):
    headers = {"Authorization": f"Bearer {token}"} if token is not None else {}
    async with session.post(f"{base}/api/action/{action}", headers=headers, json=json or {}) as r:
        return r.status, await r.text()


def test_actions_need_the_config_and_the_token(tmp_path):
    cfg = _config(tmp_path, actions=True, token=TOKEN)

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            base = f"http://127.0.0.1:{d.web.address[1]}"
            async with aiohttp.ClientSession() as s:
                refused = [await _post(s, base, "trigger"), await _post(s, base, "trigger", "wrong-token-of-any-size"),
                           await _post(s, base, "trigger", TOKEN[:-1]), await _post(s, base, "trigger", "")]
                async with s.post(f"{base}/api/action/trigger", headers={"Authorization": TOKEN}) as r:  # no "Bearer "
                    refused.append((r.status, await r.text()))
                nothing_happened = d.board.serial == 0 and d.cycles == 0
                ok = await _post(s, base, "trigger", TOKEN)
                await wait_until(lambda: d.board.serial == 1)
                loaded = await _post(s, base, "recipe", TOKEN, {"recipe": 2})
                await wait_until(lambda: d.recipe is not None and d.recipe.number == 2)
                bad = await _post(s, base, "recipe", TOKEN, {"recipe": "two"})
                unknown = await _post(s, base, "reboot", TOKEN)
            async with PlcClient("127.0.0.1", port_of(d)) as plc:
                block = await plc.device_block()
            return refused, nothing_happened, ok, loaded, bad, unknown, block, d.board.last

    refused, nothing_happened, ok, loaded, bad, unknown, block, last = asyncio.run(main())
    assert [status for status, _ in refused] == [401] * 5 and nothing_happened
    assert ok[0] == 200 and loaded[0] == 200 and bad[0] == 400 and unknown[0] == 404
    # the page's trigger ran a whole cycle as a PLC's would: a result published, and no TRIGGER_ACK left hanging
    assert block["RESULT_ID"] == 1 and block["ACTIVE_RECIPE"] == 2 and last["code_name"] == "accept"
    assert not Status(block["STATUS"]) & Status.TRIGGER_ACK


def test_actions_are_off_by_default_even_with_the_right_token(tmp_path):
    cfg = _config(tmp_path, token=TOKEN)  # a token, but actions: false (the default)
    assert cfg["web"]["actions"] is False and cfg["web"]["host"] == "127.0.0.1"

    async def main():
        async with running(cfg, inspector_factory=factory()) as d:
            base = f"http://127.0.0.1:{d.web.address[1]}"
            async with aiohttp.ClientSession() as s:
                statuses = [(await _post(s, base, a, TOKEN))[0] for a in ("trigger", "teach", "recipe")]
                async with s.get(f"{base}/api/device") as r:
                    device = await r.json()
            return statuses, device, d.cycles

    statuses, device, cycles = asyncio.run(main())
    assert statuses == [403, 403, 403] and cycles == 0 and device["actions"] is False


@pytest.mark.parametrize("web, message", [
    ({"actions": True}, "web.token: actions: true needs a token of at least 16 characters"),
    ({"actions": True, "token": "short"}, "web.token: actions: true needs a token of at least 16 characters"),
    ({"host": "localhost"}, "web.host: must be an IP address"),
    ({"live_hz": 50}, "web.live_hz: must be 0 < live_hz <= 10"),
    ({"history": 0}, "web.history: must be 1..500"),
])
def test_web_config_mistakes_name_the_key(tmp_path, web, message):
    with pytest.raises(ConfigError, match=message.replace(".", r"\.", 1)):
        write_config(tmp_path, {"web": web})


def test_a_web_port_in_use_is_a_one_line_error(tmp_path, capsys):
    import socket

    from service.cli import main

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        cfg = write_config(tmp_path, {"web": {"port": port}})
        assert main(["run", "--config", cfg["source"]]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"pinspect: error: web 127.0.0.1:{port}: cannot listen") and "Traceback" not in last

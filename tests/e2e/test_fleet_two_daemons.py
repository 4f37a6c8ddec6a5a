"""Two tractors, one silo: two `symeterd demo` processes (each its daemon, its fake devices
and its simulator of the same filling-day world, the drivers following their guidance cues)
with [fleet] on, a real mosquitto on loopback, and one tractor's link through a TCP relay the
test cuts (docs/fleet.md, "Two daemons"). Each one's merged map equals the other's after the
exchange, after its link was cut and healed, after a broker restart, and after old messages
were sent again in reverse order; two tablets (Chromium) each show the other tractor."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time

import pytest
from playwright.sync_api import expect

from symeterd.sim.devices.link_relay import LinkRelay
from tests.e2e.browser import browser, new_context  # noqa: F401 (fixtures)
from tests.e2e.live_demo import get_json, live_demo
from tests.e2e.test_dashboard_browser import free_port
from tests.hil.test_fleet_mosquitto import USERS, Broker

pytestmark = [pytest.mark.e2e, pytest.mark.hil, pytest.mark.timeout(600)]

# simulated seconds each tractor packs (live pacing), then the daemons serve on (--hold): the
# scans wait for the start-up heading check (passed 7–12 s into a correct installation)
SIM_S = 20.0


class Relay:
    """t2's Wi-Fi (symeterd/sim/devices/link_relay.py) on a loop of its own thread: the test's
    body is synchronous (Playwright)."""

    def __init__(self, target_port: int):
        self.link = LinkRelay(target_port)
        self.port = self.link.port
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True)

    def start(self) -> "Relay":
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self.link.start(), self.loop).result(5)
        return self

    def set_cut(self, on: bool) -> None:
        self.loop.call_soon_threadsafe(self.link.set_cut, on)

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self.link.close)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(5)


def _config(tmp, name: str, port: int, web: int) -> str:
    pw = tmp / f"{name}.password"
    pw.write_text(USERS[name] + "\n")
    return (f'[web]\nhost = "127.0.0.1"\nport = {web}\nview3d = false\n'
            f'[sim]\ndrive = "cue"\n'
            f'[fleet]\nenabled = true\ntractor = "{name}"\nbroker_port = {port}\npassword_file = "{pw}"\n'
            f'publish_s = 1.0\nreconnect_max_s = 0.5\nkeepalive_s = 5\n')


def fleet_of(base: str) -> dict:
    return get_json(base + "/api/status")["fleet"]


def until(cond, what: str, timeout_s: float = 120.0):
    """Poll (a bound on waiting, not a timing assertion: a live demo on a busy machine is slow)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError, KeyError):
            if (got := cond()):
                return got
        time.sleep(0.2)
    raise AssertionError(f"not reached: {what}")


def converged(a: str, b: str) -> bool:
    fa, fb = fleet_of(a), fleet_of(b)
    return (fa["connected"] and fb["connected"] and fa["outbox"] == 0 and fb["outbox"] == 0
            and fa["state_digest"] == fb["state_digest"])


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fleet")
    broker = Broker(tmp)
    asyncio.run(broker.start())
    relay = Relay(broker.port).start()
    w1, w2 = free_port(), free_port()
    (tmp / "t1").mkdir()
    (tmp / "t2").mkdir()
    try:
        with live_demo(tmp / "t1", _config(tmp, "t1", broker.port, w1), w1, "--session", "--duration", str(SIM_S),
                       "--hold") as d1, \
                live_demo(tmp / "t2", _config(tmp, "t2", relay.port, w2), w2, "--session", "--duration", str(SIM_S),
                          "--hold") as d2:
            yield {"t1": d1[0], "t2": d2[0], "broker": broker, "relay": relay}
    finally:
        relay.stop()
        broker.stop()


def test_two_daemons_hold_one_merged_map_through_a_cut_a_broker_restart_and_replays(pair):
    a, b, relay, broker = pair["t1"], pair["t2"], pair["relay"], pair["broker"]
    until(lambda: fleet_of(a)["members"].get("t2", {}).get("state") == "active"
          and fleet_of(b)["members"].get("t1", {}).get("state") == "active", "each daemon hears the other")
    until(lambda: fleet_of(a)["contributions"].get("t2") and fleet_of(b)["contributions"].get("t1"),
          "each holds the other's passes")
    relay.set_cut(True)  # t2's Wi-Fi drops: it maps alone, its changes wait in its outbox
    until(lambda: not fleet_of(b)["connected"], "t2's link is down")
    down = fleet_of(b)["counts"]
    time.sleep(2.0)  # both go on packing apart
    relay.set_cut(False)
    until(lambda: fleet_of(b)["connected"] and fleet_of(b)["counts"].get("connects", 0) > down.get("connects", 0),
          "t2 reconnects")
    broker.stop()  # the broker restarts (its persistence keeps the retained tiles and the sessions)
    until(lambda: not fleet_of(a)["connected"] and not fleet_of(b)["connected"], "both links down")
    asyncio.run(broker.start())
    # the run ends (--hold): no new tiles; each one's merged map equals the other's
    digest = until(lambda: converged(a, b) and fleet_of(a)["state_digest"], "the merged maps agree", 240.0)
    fa, fb = fleet_of(a), fleet_of(b)
    assert fa["contributions"] == fb["contributions"] and set(fa["contributions"]) == {"t1", "t2"}
    assert fa["counts"]["tiles_merged"] > 0 and fb["counts"]["tiles_merged"] > 0
    assert fb["counts"]["disconnects"] >= 1 and fa["counts"]["disconnects"] >= 1
    # every retained message again (duplicates), from a new subscription, and again in reverse
    # order by t1's own user: nothing changes
    replayed = asyncio.run(_replay(broker.port))
    assert replayed > 10
    until(lambda: fleet_of(b)["counts"].get("tiles_duplicate", 0) >= replayed // 2, "the replays arrived at t2")
    assert fleet_of(a)["state_digest"] == fleet_of(b)["state_digest"] == digest


async def _replay(port: int) -> int:
    """t1's retained tiles, as the broker holds them, published again by t1's user: first as
    they came, then in reverse order (an old network path delivering late)."""
    import aiomqtt

    got: list[tuple[str, bytes]] = []
    async with aiomqtt.Client("127.0.0.1", port, username="t1", password=USERS["t1"],
                              identifier="replayer", protocol=aiomqtt.ProtocolVersion.V5) as c:
        await c.subscribe("symeter/v1/silo/+/tiles/t1/#", qos=1)
        with contextlib.suppress(asyncio.TimeoutError):
            async with asyncio.timeout(2.0):
                async for m in c.messages:
                    got.append((str(m.topic), bytes(m.payload)))
        for topic, payload in got + got[::-1]:
            await c.publish(topic, payload, qos=1)
    return 2 * len(got)


def test_two_tablets_each_show_the_other_tractor(pair, new_context):
    for me, other in (("t1", "t2"), ("t2", "t1")):
        page = new_context().new_page()
        page.goto(pair[me] + "/")
        row = page.locator(f'[data-testid=fleet-list] li[data-tractor="{other}"]')
        expect(row).to_be_visible(timeout=60_000)
        expect(page.locator(f'[data-testid=fleet-list] li[data-tractor="{me}"]')).to_contain_text("this tractor")
        page.wait_for_function(f"() => (document.querySelector('[data-testid=map-canvas]').dataset.others || '')"
                               f".includes('{other}:')", timeout=60_000)
        toggle = page.get_by_test_id("fleet-toggle")
        expect(toggle).to_be_visible()
        toggle.click()
        expect(page.get_by_test_id("map-canvas")).to_have_attribute("data-source", "fleet")

"""What the driver sees (issue 21): figures true or absent, the driver's words, colour and
pattern, STOP with a confirmation and a summary. Headless Chromium against one real uvicorn
serving a :class:`FillingSilo` (tests/e2e/test_dashboard_browser.py) whose status the tests set."""

from __future__ import annotations

import re
from datetime import datetime, timedelta, timezone

import pytest
from playwright.sync_api import expect

from symeterd.pipeline.density import session_figures
from tests.e2e.browser import browser, new_context, shot  # noqa: F401 (fixtures)
from tests.e2e.cvd import MACHADO_2009, NORMAL, closest_pair, rgb_of
from tests.e2e.test_dashboard_browser import FillingSilo
from tests.live_server import ServerThread

pytestmark = pytest.mark.e2e

#: distinct classes of one legend stay at least this far apart (CIE 1976 ΔE*ab) for a normal,
#: a protanope's and a deuteranope's eye; a just-noticeable difference is about 2.3, and 15 is
#: "clearly another colour" at a glance in a cab (the previous palette's done/too-thick pair:
#: ΔE 12.6 for a protanope)
MIN_DELTA_E = 15.0
EYES = {"normal": NORMAL, **MACHADO_2009}


def block(loads_kg: float, gain_m3: float, *, tilt_settled: bool | None = True) -> dict:
    f = session_figures(loads_kg=loads_kg, volume_gain_m3=gain_m3, dm_fraction=0.35, packing_s=800.0, elapsed_s=900.0,
                        tractor_kg=12_000.0, mean_layer_m=0.15, mean_height_m=2.0, packed_unseen_m2=49.2,
                        unseen_sinking_m3=0.5, packed_never_seen_m2=0.0, gain_area_m2=230.0, height_sys_m=0.01,
                        tilt_settled=tilt_settled)
    return {"coverage_target": 0.42, "figures": f, "model": None, "target_dm_density_kg_m3": 240.0,
            "target_passes": 4, "max_layer_m": 0.15}


def inputs(loads: int, t: float) -> dict:
    return {"dm_fraction": 0.35, "loads": loads, "loads_t": t, "rate_t": 0.0, "delivered_t": t, "delivery_t_h": 0.0,
            "nominal_load_t": 12.0}


EVENTS = [
    {"t_utc": "2025-09-01T08:00:02Z", "source": "gnss", "kind": "disconnected", "severity": "error",
     "message": "GNSS receiver port /dev/gnss cannot be opened; check the receiver's power, USB cable and udev link."},
    {"t_utc": "2025-09-01T08:00:05Z", "source": "localization", "kind": "gnss_jump", "severity": "warning",
     "message": "GNSS position jumped 0.42 m from the prediction (chi² 31 > 16); fix ignored"},
    {"t_utc": "2025-09-01T08:00:09Z", "source": "lidar", "kind": "data_errors", "severity": "warning",
     "message": "lidar: damaged or foreign input skipped (3 time suspect); the stream continues."},
]


@pytest.fixture(scope="module")
def screen():
    state = FillingSilo(events=EVENTS)
    server = ServerThread(state).start()
    yield state, server
    server.stop()


def test_figures_are_true_or_absent_and_stop_asks_then_summarises(screen, new_context):
    state, server = screen
    state.compaction, state.inputs = block(6200.0, 2.13, tilt_settled=False), inputs(1, 6.2)
    pg = new_context().new_page()
    pg.goto(server.url)
    # one load, no full turn: the 2912 ± 1516 kg/m³ is not shown, nor what follows from it
    expect(pg.get_by_test_id("density-state")).to_have_text("needs 1 more load and one full turn")
    for figure in ("density-measured", "porosity", "dm-loss"):
        expect(pg.get_by_test_id(figure)).to_have_text("—")
    expect(pg.get_by_test_id("mass-source")).to_have_text("volume × assumed 700 kg/m³ (config)")
    expect(pg.get_by_test_id("coverage-target")).to_have_text("42 %")
    pg.screenshot(path=shot("driver-figures-absent.png"))
    # three loads on a day's gain: the one density, where it comes from, and the mass made of it
    state.compaction, state.inputs = block(36_000.0, 59.4), inputs(3, 36.0)
    expect(pg.get_by_test_id("density-measured")).to_have_text("609 ± 24 kg/m³ · 213 DM")
    expect(pg.get_by_test_id("density-source")).to_have_text("· loads ÷ mapped gain")
    expect(pg.get_by_test_id("density-state")).to_have_text("final (± 0.4 % unseen)")
    expect(pg.get_by_test_id("mass-source")).to_have_text("volume × density from loads (609 kg/m³)")
    expect(pg.get_by_test_id("porosity")).to_have_text(re.compile(r"^0\.\d\d ± 0\.\d\d$"))
    expect(pg.get_by_test_id("dm-loss")).to_have_text(re.compile(r"^1\d\.\d %$"))
    # an impossible density (one load on almost no gain, porosity < 0) is never a figure
    state.compaction = dict(block(36_000.0, 2.0), figures=dict(block(36_000.0, 2.0)["figures"], density_std_pct=1.0))
    expect(pg.get_by_test_id("density-measured")).to_have_text("—")
    expect(pg.get_by_test_id("density-state")).to_contain_text("is not possible")
    # the volume's range holds what the area not seen could hold, as large as its ±
    unseen, rng = pg.get_by_test_id("volume-unseen"), pg.get_by_test_id("volume-range")
    expect(unseen).to_contain_text("m² not seen: it could hold up to")
    assert unseen.evaluate("e => getComputedStyle(e).fontSize") == rng.evaluate("e => getComputedStyle(e).fontSize")

    # STOP asks first and shows the session's summary (on the same page: one page load less)
    state.compaction, state.inputs = block(36_000.0, 59.4), inputs(3, 36.0)
    started = datetime.now(timezone.utc) - timedelta(hours=1, minutes=25, seconds=10)
    state.session = {"id": 7, "started_utc": started.isoformat(timespec="seconds"), "running": True}
    stops = state.stop_calls
    expect(pg.get_by_test_id("density-measured")).to_have_text("609 ± 24 kg/m³ · 213 DM")
    button, dialog = pg.get_by_test_id("session-button"), pg.get_by_test_id("stop-dialog")
    expect(button).to_have_attribute("data-running", "true")
    button.click()
    expect(dialog).to_be_visible()
    expect(dialog).to_contain_text("STOP THE SESSION?")
    pg.get_by_test_id("stop-cancel").click()  # keep packing: nothing sent
    expect(dialog).to_be_hidden()
    assert state.stop_calls == stops
    expect(button).to_have_attribute("data-running", "true")
    button.click()
    pg.get_by_test_id("stop-confirm").click()
    expect(dialog).to_contain_text("SESSION STOPPED")
    assert state.stop_calls == stops + 1
    expect(button).to_have_attribute("data-running", "false")
    summary = pg.get_by_test_id("session-summary")
    expect(summary.get_by_test_id("summary-duration")).to_have_text(re.compile(r"^1 h 2[56] min$"))
    expect(summary.get_by_test_id("summary-volume")).to_have_text(re.compile(r"^\d+\.\d m³ \(−1\.2 / \+\d+\.\d m³\)$"))
    expect(summary.get_by_test_id("summary-mass")).to_contain_text("volume × density from loads")
    expect(summary.get_by_test_id("summary-packed")).to_have_text("42 %")
    expect(summary.get_by_test_id("summary-density")).to_have_text("609 ± 24 kg/m³ · 213 DM (loads ÷ mapped gain)")
    expect(summary.get_by_test_id("summary-alerts")).to_have_text("none")
    box = pg.get_by_test_id("summary-close").bounding_box()
    assert box["height"] >= 56 and box["width"] >= 120  # a gloved finger hits it
    pg.screenshot(path=shot("driver-stop-summary.png"))
    pg.get_by_test_id("summary-close").click()
    expect(dialog).to_be_hidden()
    state.session = None


def test_words_for_drivers_diagnostics_palette_and_night_mode(screen, new_context):
    state, server = screen
    pg = new_context().new_page()
    pg.goto(server.url)
    events = pg.get_by_test_id("events")
    expect(events.locator("li")).to_have_count(1)  # chi² and skipped-input counts are not the driver's
    row = events.locator("li").first
    expect(row).to_contain_text("GNSS receiver not found — check its USB cable")
    expect(row.get_by_test_id("event-detail")).to_be_hidden()
    assert "/dev/gnss" not in row.inner_text()  # the port is the installer's word
    row.click()  # the technical detail one tap away
    expect(row.get_by_test_id("event-detail")).to_contain_text("GNSS receiver port /dev/gnss cannot be opened")
    diag = new_context().new_page()
    diag.goto(server.url + "diagnostics")
    table = diag.get_by_test_id("diag-events")
    expect(table).to_contain_text("chi² 31 > 16")
    expect(table).to_contain_text("3 time suspect")
    expect(diag.get_by_test_id("diag-sensor-lidar")).to_contain_text("UTM-30LX-EW streaming at 40 Hz")
    expect(diag.get_by_test_id("diag-figures")).to_contain_text("density")
    diag.close()
    check_palette_and_night(state, pg)


#: the legend of one map layer as the page draws it, its chips' colours and pattern classes by
#: label (drawn without the map for a moment: the fixture's map has no compaction layers, and
#: without them the page shows the passes for every compaction tab)
LEGEND_JS = """(layer) => {
  const map = ui.map, before = ui.layer;
  ui.map = null; ui.layer = layer; renderLegend();
  const out = Object.fromEntries([...document.querySelectorAll('[data-testid=legend] .chip')].map((c) =>
    [c.parentElement.textContent.trim(), {colour: c.dataset.colour || null, cls: c.className}]));
  ui.map = map; ui.layer = before; renderLegend();
  return out;
}"""


def check_palette_and_night(state, pg) -> None:
    """The legends' classes stay apart for colour-blind drivers; night mode."""
    state.compaction = block(36_000.0, 59.4)
    pg.wait_for_function("document.querySelector('[data-testid=map-canvas]').dataset.frames > 0")
    legends = {}
    for layer, classes in (("advice", 3), ("layer_passes", 5), ("thickness", 6)):
        chips = pg.evaluate(LEGEND_JS, layer)
        legends[layer] = {k: rgb_of(c["colour"]) for k, c in chips.items() if c["colour"]}
        assert len(legends[layer]) == classes, chips
        # the states that matter carry a pattern as well: not seen hatched, too thick striped
        assert "hatch" in chips["not seen"]["cls"]
    advice = pg.evaluate(LEGEND_JS, "advice")
    assert "striped" in advice["TOO THICK"]["cls"] and "striped" not in advice["DONE"]["cls"]
    assert "striped" in pg.evaluate(LEGEND_JS, "thickness")["> 20 cm"]["cls"]
    # the legend as drawn with the live map (passes) is the same palette
    pg.get_by_test_id("layer-passes").click()
    expect(pg.get_by_test_id("legend").locator(".chip[data-colour]")).to_have_count(5)
    # sensor badges (OK / WARN / FAULT) and START / STOP, as the page paints them
    badge_bg = pg.evaluate("""() => { const b = document.createElement('div'); b.className = 'badge';
      document.body.append(b); const out = {};
      for (const s of ['ok', 'warn', 'error', 'unknown']) { b.dataset.state = s; out[s] = getComputedStyle(b).backgroundColor; }
      b.remove(); return out; }""")
    legends["badges"] = {k: rgb_of(v) for k, v in badge_bg.items()}
    for name, colours in legends.items():
        for eye, matrix in EYES.items():
            de, a, b = closest_pair(colours, matrix)
            assert de >= MIN_DELTA_E, f"{name}: {a!r} and {b!r} look alike to a {eye} eye (ΔE {de:.1f})"
    # red means a fault and nothing else: no legend class is the fault red
    fault = legends["badges"]["error"]
    for name in ("advice", "layer_passes", "thickness"):
        assert all(closest_pair({"x": c, "fault": fault})[0] >= MIN_DELTA_E for c in legends[name].values()), name
    # the check tells palettes apart: the previous done / too-thick pair fails it for a protanope
    assert closest_pair({"done": rgb_of("#0b7a2e"), "thick": rgb_of("#d7191c")}, MACHADO_2009["protanopia"])[0] < MIN_DELTA_E
    # night mode: a dark page and map, kept across a reload
    pg.get_by_test_id("night-toggle").click()
    expect(pg.locator("body")).to_have_class(re.compile(r"\bnight\b"))
    dark = pg.evaluate("() => getComputedStyle(document.body).backgroundColor")
    assert sum(rgb_of(dark)) < 3 * 40
    corner = pg.evaluate("""() => { const c = document.querySelector('[data-testid=map-canvas]');
      return Array.from(c.getContext('2d').getImageData(1, 1, 1, 1).data.slice(0, 3)); }""")
    assert sum(corner) < 3 * 40  # the map's background, not a white box in the dark cab
    pg.screenshot(path=shot("driver-night.png"))
    pg.reload()
    expect(pg.locator("body")).to_have_class(re.compile(r"\bnight\b"))
    pg.get_by_test_id("night-toggle").click()
    expect(pg.locator("body")).not_to_have_class(re.compile(r"\bnight\b"))


# ------------------------------------------------------------------ guidance and the three layouts

GUIDANCE = {"state": "lane", "lane": {"v_m": 1.3, "u0_m": 1.4, "u1_m": 14.0, "width_m": 2.55, "inner_m": 0.68,
                                      "outer_m": 1.22, "number": 3},
            "direction": "up", "direction_sign": 1, "offset_cm": 23, "steer": "right", "to_go_m": 11.6,
            "lane_done_share": 0.4, "lanes_done": 2, "lane_done": None, "target_passes": 4}
TRACTOR = {"wheelbase_m": 2.9, "front_track_m": 1.9, "rear_track_m": 1.9, "front_tyre_width_m": 0.54,
           "rear_tyre_width_m": 0.65}
#: the three layouts of docs/dashboard.md ("Layouts")
VIEWPORTS = ((1280, 800), (800, 1280), (390, 844))
#: the map and the three key figures: above the fold in every layout
ABOVE_FOLD = ("map-canvas", "volume", "coverage-target", "guidance-cue")
#: elements that must not overlap one another (nor be cut off)
BLOCKS = ("map-canvas", "volume", "packed", "guidance-cue", "session-button", "compaction", "legend", "badge-lidar",
          "badge-imu", "badge-gnss", "night-toggle", "history-link", "diagnostics-link", "silos-open", "settings-open",
          "events")

LAYOUT_JS = """([blocks]) => {
  const box = (e) => { const r = e.getBoundingClientRect(); return {x: r.x, y: r.y, w: r.width, h: r.height}; };
  const shown = (e) => e.offsetParent !== null && !e.closest('[hidden]') && getComputedStyle(e).visibility !== 'hidden';
  const out = {blocks: {}, controls: [], clipped: []};
  for (const id of blocks) { const e = document.querySelector(`[data-testid="${id}"]`); if (e && shown(e)) out.blocks[id] = box(e); }
  for (const e of document.querySelectorAll('button, a[href], input, .tab')) {
    if (!shown(e)) continue;
    out.controls.push({id: e.dataset.testid || e.id || e.textContent.trim(), ...box(e)});
  }
  // text cut off or spilling out: wider than its box (a badge reading "LIDAR O"), or taller
  // than a box that hides its overflow
  for (const e of document.querySelectorAll('.badge, .badge > span, .tab, .cue-offset, .cue-row > span, #cov-target, #vol, .session .s-label, .k')) {
    const hides = getComputedStyle(e).overflow !== 'visible';
    if (shown(e) && (e.scrollWidth > e.clientWidth + 1 || (hides && e.scrollHeight > e.clientHeight + 1))) out.clipped.push(e.id || e.className || e.textContent);
  }
  return out;
}"""

#: every shown control scrolled to and hit at its centre: what a finger there would press
TAP_JS = """() => {
  const shown = (e) => e.offsetParent !== null && !e.closest('[hidden]');
  const missed = [];
  for (const e of document.querySelectorAll('button, a[href], input, .tab')) {
    if (!shown(e)) continue;
    e.scrollIntoView({block: 'center', inline: 'center'});
    const r = e.getBoundingClientRect();
    const hit = document.elementFromPoint(r.x + r.width / 2, r.y + r.height / 2);
    if (!(hit === e || e.contains(hit))) missed.push([e.dataset.testid || e.id || e.textContent.trim(), hit && (hit.id || hit.className)]);
  }
  return missed;
}"""


def _overlap(a: dict, b: dict) -> float:
    return max(0.0, min(a["x"] + a["w"], b["x"] + b["w"]) - max(a["x"], b["x"])) * \
        max(0.0, min(a["y"] + a["h"], b["y"] + b["h"]) - max(a["y"], b["y"]))


def test_guidance_cue_lane_done_follow_mode_and_the_three_layouts(screen, new_context):
    """The cue as the daemon sends it, the lane-done moment, the heading-up map; at 1280×800,
    800×1280 and 390×844 the map and the three key figures above the fold, no element over
    another, nothing cut off, every control at least 48 px and hit where it is drawn.
    Screenshots go to the screenshots folder (tests/e2e/browser.py, ``shot``)."""
    state, server = screen
    state.compaction = dict(block(36_000.0, 59.4), guidance=dict(GUIDANCE), tractor=TRACTOR)
    state.inputs = inputs(3, 36.0)
    state.session = {"id": 9, "started_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"), "running": True}
    try:
        for w, h in VIEWPORTS:
            pg = new_context(viewport={"width": w, "height": h}).new_page()
            pg.goto(server.url)
            pg.wait_for_function("document.querySelector('[data-testid=map-canvas]').dataset.frames > 0")
            cue = pg.get_by_test_id("guidance-cue")
            expect(cue).to_have_attribute("data-state", "steer-right")
            expect(pg.get_by_test_id("cue-offset")).to_have_text("23 cm")
            expect(pg.get_by_test_id("cue-direction")).to_have_text("▲ UP the silo")
            expect(pg.get_by_test_id("cue-to-go")).to_have_text("12 m to go")
            expect(pg.get_by_test_id("coverage-target")).to_have_text("42 %")
            pg.screenshot(path=shot(f"driver-{w}x{h}.png"))
            lay = pg.evaluate(LAYOUT_JS, [list(BLOCKS + ABOVE_FOLD)])
            where = f"{w}×{h}"
            for tid in ABOVE_FOLD:
                b = lay["blocks"].get(tid)
                assert b is not None, f"{where}: {tid} not shown"
                assert b["x"] >= 0 and b["y"] >= 0 and b["x"] + b["w"] <= w + 0.5 and b["y"] + b["h"] <= h + 0.5, \
                    f"{where}: {tid} not above the fold: {b}"
            assert lay["blocks"]["map-canvas"]["h"] >= 180, f"{where}: map {lay['blocks']['map-canvas']}"
            names = sorted(set(BLOCKS) & set(lay["blocks"]))
            overlaps = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]
                        if _overlap(lay["blocks"][a], lay["blocks"][b]) > 1.0]
            assert not overlaps, f"{where}: overlapping {overlaps}"
            assert not lay["clipped"], f"{where}: cut off {lay['clipped']}"
            small = [(c["id"], round(c["w"]), round(c["h"])) for c in lay["controls"] if c["w"] < 48 or c["h"] < 48]
            assert not small, f"{where}: controls under 48 px {small}"
            missed = pg.evaluate(TAP_JS)
            assert not missed, f"{where}: controls covered where they are drawn (control, what is hit) {missed}"
            pg.evaluate("() => { document.querySelector('main').scrollTop = 0; document.querySelector('.side').scrollTop = 0; }")
            if (w, h) == VIEWPORTS[0]:
                # the header in three short rows (name; session and version; the links), not five:
                # every row it takes, the map loses
                header_px = pg.evaluate("document.querySelector('header.top').getBoundingClientRect().height")
                assert header_px <= 140, f"{where}: header {header_px:.0f} px tall"
                # the heading-up, tractor-following map beside the whole-silo view
                canvas = pg.get_by_test_id("map-canvas")
                pg.get_by_test_id("follow-toggle").click()
                expect(canvas).to_have_attribute("data-view", "follow")
                expect(pg.get_by_test_id("follow-toggle")).to_have_attribute("aria-pressed", "true")
                pg.screenshot(path=shot(f"driver-{w}x{h}-follow.png"))
                pg.get_by_test_id("follow-toggle").click()
                expect(canvas).to_have_attribute("data-view", "silo")
                # the lane-done moment, with where the next lane is; then on the line
                state.compaction = dict(state.compaction, guidance=dict(
                    GUIDANCE, lane_done={"t_ns": 1, "number": 2, "v_m": 0.0, "complete": True}))
                expect(cue).to_have_attribute("data-state", "lane-done")
                expect(pg.get_by_test_id("cue-offset")).to_have_text("LANE DONE ✓")
                expect(pg.get_by_test_id("cue-note")).to_have_text("next lane 1.3 m to the left")
                pg.screenshot(path=shot(f"driver-{w}x{h}-lane-done.png"))
                state.compaction = dict(state.compaction, guidance=dict(GUIDANCE, offset_cm=-4, steer="on line"))
                expect(cue).to_have_attribute("data-state", "on-line")
                expect(pg.get_by_test_id("cue-offset")).to_have_text("ON LINE")
                state.compaction = dict(state.compaction, guidance=dict(GUIDANCE))
            pg.close()
    finally:
        state.session = None
        state.compaction = block(36_000.0, 59.4)

// Unit tests of web/display.js (the playout buffer and the pacing measure): `node --test tests/js/`
// (tests/test_web_units.py runs them in the pytest run).
import test from "node:test";
import assert from "node:assert/strict";
import { bracket, createPlayout, lerpFrame, pacing } from "../../web/display.js";

const PERIOD = 20;  // 50 steps/s
const frame = (t, extra = {}) => ({ t, seq: t, lander: [t * 0.1, 10 - t * 0.05, 0.01 * t],
  legs: [[t * 0.1 - 0.3, 9, 0, 0], [t * 0.1 + 0.3, 9, 0, 0]], main: 0, side: 0, time_left: 20 - t * 0.02, ...extra });

// A tiny deterministic random source (the tests must not depend on Math.random).
function rng(seed) {
  let s = seed >>> 0;
  return () => ((s = (s * 1664525 + 1013904223) >>> 0) / 2 ** 32);
}

/** Frames t = 1..n sent every PERIOD ms from `start`, arriving after `delay(t)` ms, in order
 * (TCP: a frame never overtakes the one before it). Returns [{at, frame}] sorted by arrival. */
function arrivals(n, delay, start = 1000) {
  const out = [];
  let prev = -Infinity;
  for (let t = 1; t <= n; t++) {
    const at = Math.max(prev, start + t * PERIOD + delay(t));
    out.push({ at, frame: frame(t) });
    prev = at;
  }
  return out;
}

/** Play `arr` into a playout, sampling at 60 Hz; returns the draws {at, pos, newest, x, starved}. */
function play(playout, arr, until) {
  const draws = [];
  let i = 0;
  playout.push(frame(0), 0);
  for (let now = 1000; now < until; now += 1000 / 60) {
    while (i < arr.length && arr[i].at <= now) playout.push(arr[i].frame, arr[i++].at);
    const s = playout.sample(now);
    draws.push({ at: now, pos: s.pos, newest: s.newest, x: s.frame.lander[0], starved: s.starved });
  }
  return draws;
}

test("lerpFrame interpolates the pose and takes the newer frame's engines", () => {
  const a = frame(4), b = frame(5, { main: 0.8, side: -1, intervened: true });
  const m = lerpFrame(a, b, 0.25);
  assert.ok(Math.abs(m.lander[0] - 0.425) < 1e-12);
  assert.ok(Math.abs(m.t - 4.25) < 1e-12);
  assert.equal(m.main, 0.8);
  assert.equal(m.side, -1);
  assert.equal(m.intervened, true);
  assert.equal(lerpFrame(a, b, 0), a);
  assert.equal(lerpFrame(a, b, 1), b);
});

test("bracket finds the frames around a position, across a gap in t", () => {
  const frames = [frame(1), frame(2), frame(5), frame(6)];
  assert.deepEqual(bracket(frames, 3.5).map((x) => (typeof x === "number" ? x : x.t)), [2, 5, 0.5]);
  assert.equal(bracket(frames, 0)[0].t, 1);
  assert.equal(bracket(frames, 9)[1], null);
});

test("interpolate: false draws the newest frame, and a frame not newer than it is ignored", () => {
  const p = createPlayout({ display: { interpolate: false, delay_ms: 40 }, periodMs: PERIOD });
  assert.equal(p.sample(0), null);
  p.push(frame(0), 0);
  p.push(frame(1), 20);
  p.push(frame(2), 25);
  assert.equal(p.push(frame(1), 30), false);
  assert.equal(p.sample(40).frame.t, 2);
});

test("on a steady stream interpolation advances evenly: no repeated or skipped display frame", () => {
  const p = createPlayout({ display: { interpolate: true, delay_ms: 40 }, periodMs: PERIOD });
  const draws = play(p, arrivals(300, () => 2), 7000).filter((d) => d.pos > 0 && d.pos < 300);
  const pace = pacing(draws, PERIOD);
  assert.ok(pace.frames > 300);
  assert.equal(pace.repeats, 0);
  assert.equal(pace.skips, 0);
  assert.ok(pace.meanError < 0.01, `mean error ${pace.meanError}`);
  // the drawn position sits delay_ms behind the newest frame
  const lag = draws.slice(60).map((d) => d.newest - d.pos);
  assert.ok(Math.min(...lag) >= 1 && Math.max(...lag) <= 3.1, `lag ${Math.min(...lag)}..${Math.max(...lag)}`);
});

test("drawing the newest frame at 50 steps/s on a 60 Hz screen repeats one display frame in six", () => {
  const p = createPlayout({ display: { interpolate: false, delay_ms: 0 }, periodMs: PERIOD });
  const draws = play(p, arrivals(300, () => 2), 7000).filter((d) => d.pos > 0 && d.pos < 300);
  const pace = pacing(draws, PERIOD);
  assert.ok(Math.abs(pace.repeatShare - 1 / 6) < 0.02, `repeat share ${pace.repeatShare}`);
  assert.equal(pace.skips, 0);
});

for (const [name, delay] of [
  ["jitter of +-30 ms", (r => () => 100 + 60 * (r() - 0.5))(rng(1))],
  ["bursts: frames held and released five at a time", (t) => 100 - (t % 5) * PERIOD],
  ["a 600 ms stall, then the backlog at once", (t) => (t >= 100 && t < 130 ? 600 - (t - 100) * PERIOD : 0)],
]) {
  test(`late or bursty frames never move the lander backwards (${name})`, () => {
    for (const interpolate of [true, false]) {
      const p = createPlayout({ display: { interpolate, delay_ms: 40 }, periodMs: PERIOD });
      const draws = play(p, arrivals(300, delay), 8000);
      for (let i = 1; i < draws.length; i++) {
        assert.ok(draws[i].pos >= draws[i - 1].pos, `position went back at draw ${i} (interpolate ${interpolate})`);
        assert.ok(draws[i].x >= draws[i - 1].x - 1e-12, `lander moved back at draw ${i}`);
        assert.ok(draws[i].pos <= draws[i].newest, "drawn a frame that has not arrived");
      }
      assert.equal(draws[draws.length - 1].pos, 300, "the playout reached the last frame");
    }
  });
}

test("after a stall the interpolated playout catches up with the stream", () => {
  const p = createPlayout({ display: { interpolate: true, delay_ms: 40 }, periodMs: PERIOD });
  const arr = arrivals(400, (t) => (t >= 100 ? 150 : 0));  // from step 100 on, every frame 150 ms later
  const draws = play(p, arr, 10_500);
  const late = draws.filter((d) => d.at > 7000 && d.pos < 400);
  const lag = late.map((d) => d.newest - d.pos);
  assert.ok(Math.max(...lag) <= 3.1, `still ${Math.max(...lag)} steps behind long after the stall`);
  const pace = pacing(late, PERIOD);
  assert.equal(pace.repeats + pace.skips, 0);
});

test("pacing counts repeats and skips of a drawn sequence, within an episode only", () => {
  const draws = [{ at: 0, pos: 1, ep: 0 }, { at: 16, pos: 2, ep: 0 }, { at: 32, pos: 2, ep: 0 },
    { at: 48, pos: 4, ep: 0 }, { at: 64, pos: 1, ep: 1 }];
  const pace = pacing(draws, PERIOD);
  assert.deepEqual([pace.frames, pace.repeats, pace.skips], [3, 1, 1]);
});

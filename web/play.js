// @ts-check
// The standalone game page (play.html): /static/play.html?token=PARTICIPANT_TOKEN runs the
// participant's current block; &check=1 the input check instead; &measure=1 records every frame's
// arrival, every drawn position and every changed input in window.__idaMeasure (for
// benchmarks/display.py and the tests). The study page uses game.js directly.

import { runBlock, createInputCheck, gameUrl, inputCheckUrl } from "./game.js";

const params = new URLSearchParams(location.search);
const token = params.get("token") || "";
const container = /** @type {HTMLElement} */ (document.getElementById("game"));

function say(text) {
  const p = document.createElement("p");
  p.id = "result";
  p.textContent = text;
  document.body.append(p);
}

if (params.get("check")) {
  createInputCheck({ container, wsUrl: inputCheckUrl(token),
    onEvent: (ev) => { if (ev.type === "complete") say("input check complete"); } });
} else {
  const measure = params.get("measure") ? { frames: [], draws: [], inputs: [], events: [] } : null;
  if (measure) Object.assign(window, { __idaMeasure: measure });
  runBlock({ container, wsUrl: gameUrl(token), measure,
    onEvent: (ev) => { if (measure && ev.type !== "frame") measure.events.push({ at: performance.now(), ...ev }); } })
    .then((r) => say(`block done: ${r.completed} episodes`))
    .catch((err) => say(`error: ${err.code}: ${err.message}`));
}

// The participant's game client (plain ES module, no build step).
//
// Exports
//   runBlock({container, wsUrl, mapping, onEvent}) -> Promise<{completed}>
//     Draws the game into `container`, streams keyboard/gamepad input to the server and resolves
//     when the server says the block is done (after its last episode is saved). It reconnects by
//     itself after a dropped connection (the server restarts the interrupted episode). It rejects
//     with an Error whose `.code` is "unknown_token", "no_block", "replaced" or "connection_lost".
//     onEvent(msg) sees every server message (hello, episode, frame, outcome, block_done, error)
//     plus {type: "reconnecting", attempt} and {type: "connected"}.
//   createInputCheck({container, wsUrl, mapping, onEvent}) -> {stop(), result()}
//     The input-check screen: shows live what the server receives (its echo of each input) and
//     ticks off "left", "right" and "main" once the server has seen each. onEvent({type: "passed",
//     check, device, gamepadId}) fires for each new one and {type: "complete", ...} when all are.
//   gameUrl(token) / inputCheckUrl(token): the websocket URLs for a participant token.
//   DEFAULT_MAPPING: the default gamepad mapping (the protocol's input.gamepad overrides it).
//
// Messages: client → server {"type":"input","seq","t","main","side"} and {"type":"ping","t"};
// server → client: see server/ida_study/app/game/session.py. The mode of a block is never sent.

import { createInput, DEFAULT_MAPPING } from "./input.js";
import { createRenderer } from "./render.js";

export { DEFAULT_MAPPING };

const OUTCOME_TEXT = {
  landed: ["Landed!", "#5be37d"],
  crashed: ["Crashed", "#ff6b5b"],
  timeout: ["Out of time", "#ffd25b"],
  rested_off_pad: ["Landed off the pad", "#ffd25b"],
};
const RESEND_MS = 250;  // resend an unchanged input this often, so the server's record stays fresh
const RECONNECT_TRIES = 30;

function wsBase() {
  return (location.protocol === "https:" ? "wss://" : "ws://") + location.host;
}
export function gameUrl(token) { return `${wsBase()}/ws/game/${encodeURIComponent(token)}`; }
export function inputCheckUrl(token) { return `${wsBase()}/ws/input-check/${encodeURIComponent(token)}`; }

function clientMs() { return performance.timeOrigin + performance.now(); }

function el(tag, cls, text) {
  const e = document.createElement(tag);
  if (cls) e.className = cls;
  if (text !== undefined) e.textContent = text;
  return e;
}

function makeView(container) {
  container.replaceChildren();
  const wrap = el("div", "ida-game");
  const canvas = el("canvas", "ida-canvas");
  canvas.width = 600; canvas.height = 400;
  canvas.tabIndex = 0;  // focusable, so keys reach the page without a click elsewhere
  canvas.setAttribute("aria-label", "Lunar Lander game");
  const status = el("p", "ida-status", "Connecting…");
  status.setAttribute("role", "status");
  wrap.append(canvas, status);
  container.append(wrap);
  return { canvas, status };
}

function gameError(code, message) {
  const err = new Error(message);
  err.code = code;
  return err;
}

/** Sends input messages: on change, and every RESEND_MS while unchanged. */
function inputSender() {
  let seq = 0, last = null, lastAt = 0;
  return {
    maybeSend(ws, inp) {
      const now = performance.now();
      const changed = !last || last.main !== inp.main || last.side !== inp.side;
      if (!ws || ws.readyState !== WebSocket.OPEN || (!changed && now - lastAt < RESEND_MS)) return;
      ws.send(JSON.stringify({ type: "input", seq: seq++, t: clientMs(), main: inp.main, side: inp.side }));
      last = { main: inp.main, side: inp.side }; lastAt = now;
    },
    reset() { last = null; },
  };
}

export function runBlock({ container, wsUrl, mapping = DEFAULT_MAPPING, onEvent = () => {} }) {
  const view = makeView(container);
  const renderer = createRenderer(view.canvas);
  const input = createInput({ mapping });
  const sender = inputSender();
  view.canvas.focus();

  return new Promise((resolve, reject) => {
    let ws = null, frame = null, hello = null, episode = null, outcome = null;
    let countdownUntil = 0, finished = false, attempts = 0, raf = 0;

    // Animation frames stop in a hidden tab; this keeps input flowing (and a released key released).
    const poll = setInterval(() => { if (!finished) sender.maybeSend(ws, input.read()); }, 100);
    const onBlur = () => sender.maybeSend(ws, { main: -1, side: 0 });  // keys held when the tab lost focus
    window.addEventListener("blur", onBlur);
    // A hidden tab pauses the episode on the server (app/game/pause.py); shown again, it counts down.
    let paused = false;
    const sendVisibility = () => {
      if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ type: "visibility", hidden: document.visibilityState === "hidden" }));
    };
    document.addEventListener("visibilitychange", sendVisibility);

    function end(fn, value) {
      finished = true;
      cancelAnimationFrame(raf);
      clearInterval(poll);
      window.removeEventListener("blur", onBlur);
      document.removeEventListener("visibilitychange", sendVisibility);
      input.dispose();
      fn(value);
    }

    function overlay() {
      const o = {};
      if (hello) {
        const idx = episode ? episode.index + 1 : hello.block.completed + 1;
        o.hud = [`${hello.block.label} · episode ${Math.min(idx, hello.block.n_episodes)} of ${hello.block.n_episodes}`,
          frame ? `${Math.max(0, frame.time_left).toFixed(1)} s` : ""];
      }
      if (frame && frame.intervened) o.flag = "assistant acting";
      const now = performance.now();
      if (paused) {
        Object.assign(o, { banner: "Paused", sub: "The game waits while this tab is hidden" });
      } else if (outcome) {
        const [text, color] = OUTCOME_TEXT[outcome.outcome] || [outcome.outcome, "#ffffff"];
        Object.assign(o, { banner: text, color, sub: `${outcome.completed} of ${outcome.n_episodes} done` });
      } else if (countdownUntil > now) {
        o.banner = String(Math.ceil((countdownUntil - now) / 1000));
        o.sub = "Get ready";
      }
      return o;
    }

    function loop() {
      if (finished) return;
      sender.maybeSend(ws, input.read());
      renderer.draw(frame, overlay());
      raf = requestAnimationFrame(loop);
    }

    function onMessage(ev) {
      let msg;
      try { msg = JSON.parse(ev.data); } catch { return; }
      onEvent(msg);
      switch (msg.type) {
        case "hello":
          hello = msg; attempts = 0;
          view.status.textContent = msg.aborted ? "Reconnected: the interrupted episode starts again." : "";
          break;
        case "episode":
          episode = msg; outcome = null; frame = null;
          renderer.setEpisode(msg);
          countdownUntil = performance.now() + 1000 * msg.countdown_s;
          break;
        case "frame":
          frame = msg;
          break;
        case "outcome":
          outcome = msg;
          break;
        case "paused":
          paused = true;
          view.status.textContent = "Paused: the episode waits while this tab is hidden.";
          break;
        case "resumed":
          paused = false;
          view.status.textContent = "";
          if (msg.countdown_s > 0) countdownUntil = performance.now() + 1000 * msg.countdown_s;
          break;
        case "block_done":
          view.status.textContent = "Done! Saving finished.";
          renderer.draw(frame, { banner: "Round complete", sub: "Thank you" });
          end(resolve, { completed: msg.completed });
          break;
        case "error":
          if (msg.error === "unknown_token" || msg.error === "no_block" || msg.error === "no_controller") {
            view.status.textContent = msg.detail;
            end(reject, gameError(msg.error, msg.detail));
          } else {
            console.warn("server:", msg.error, msg.detail);
          }
          break;
        default:
          break;
      }
    }

    function connect() {
      ws = new WebSocket(wsUrl);
      sender.reset();
      ws.onopen = () => { onEvent({ type: "connected" }); view.canvas.focus(); if (document.visibilityState === "hidden") sendVisibility(); };
      ws.onmessage = onMessage;
      ws.onclose = (ev) => {
        if (finished) return;
        if (ev.code === 4000) {
          view.status.textContent = "This study is open in another tab or window; continue there.";
          end(reject, gameError("replaced", view.status.textContent));
          return;
        }
        if (ev.code === 4404 || ev.code === 4409) {
          end(reject, gameError(ev.code === 4404 ? "unknown_token" : "no_block", ev.reason));
          return;
        }
        if (attempts >= RECONNECT_TRIES) {
          view.status.textContent = "The connection to the server was lost. Please reload the page.";
          end(reject, gameError("connection_lost", view.status.textContent));
          return;
        }
        attempts += 1;
        frame = null; outcome = null; countdownUntil = 0;
        view.status.textContent = "Connection lost: reconnecting… (the game is paused)";
        onEvent({ type: "reconnecting", attempt: attempts });
        setTimeout(connect, Math.min(5000, 300 * 2 ** Math.min(attempts, 4)));
      };
    }

    connect();
    raf = requestAnimationFrame(loop);
  });
}

export function createInputCheck({ container, wsUrl, mapping = DEFAULT_MAPPING, onEvent = () => {} }) {
  container.replaceChildren();
  const box = el("div", "ida-input-check");
  const checks = { left: "Steer left", right: "Steer right", main: "Main engine" };
  const items = {};
  const list = el("ul", "ida-checks");
  for (const [key, text] of Object.entries(checks)) {
    items[key] = el("li", "ida-check", text);
    list.append(items[key]);
  }
  const bars = el("div", "ida-bars");
  const mainBar = el("div", "ida-bar"), sideBar = el("div", "ida-bar");
  const mainFill = el("span", "ida-fill"), sideFill = el("span", "ida-fill ida-fill-side");
  mainBar.append(el("label", "", "Main engine (server)"), mainFill);
  sideBar.append(el("label", "", "Side engines (server)"), sideFill);
  bars.append(mainBar, sideBar);
  const device = el("p", "ida-device", "Press the keys or move the gamepad.");
  device.setAttribute("role", "status");
  box.append(bars, list, device);
  container.append(box);

  const input = createInput({ mapping });
  const sender = inputSender();
  const passed = new Set();
  let ws = null, raf = 0, stopped = false, lastDevice = "keyboard", lastPad = null;

  function show(echo) {
    const main = echo.main > 0 ? echo.main : 0;
    mainFill.style.width = `${Math.round(100 * main)}%`;
    sideFill.style.left = `${50 + Math.min(0, echo.side) * 50}%`;
    sideFill.style.width = `${Math.abs(echo.side) * 50}%`;
    const seen = [];
    if (echo.side < -0.5) seen.push("left");
    if (echo.side > 0.5) seen.push("right");
    if (echo.main > 0) seen.push("main");
    for (const c of seen) {
      if (passed.has(c)) continue;
      passed.add(c);
      items[c].classList.add("ida-passed");
      onEvent({ type: "passed", check: c, device: lastDevice, gamepadId: lastPad });
      if (passed.size === 3) onEvent({ type: "complete", passed: [...passed], device: lastDevice, gamepadId: lastPad });
    }
  }

  function connect() {
    ws = new WebSocket(wsUrl);
    sender.reset();
    ws.onmessage = (ev) => {
      const msg = JSON.parse(ev.data);
      if (msg.type === "input_echo") show(msg);
      else if (msg.type === "error") device.textContent = msg.detail;
    };
    ws.onclose = (ev) => { if (!stopped && ev.code !== 4404) setTimeout(connect, 1000); };
  }

  function loop() {
    if (stopped) return;
    const inp = input.read();
    lastDevice = inp.device; lastPad = inp.gamepadId;
    device.textContent = inp.gamepadId ? `Gamepad: ${inp.gamepadId}` : "Keyboard (arrow keys or W A D)";
    sender.maybeSend(ws, inp);
    raf = requestAnimationFrame(loop);
  }

  connect();
  raf = requestAnimationFrame(loop);
  return {
    result() { return { passed: [...passed], device: lastDevice, gamepadId: lastPad }; },
    stop() { stopped = true; cancelAnimationFrame(raf); input.dispose(); if (ws) ws.close(1000, "input check done"); },
  };
}

// @ts-check
// The dashboard's readiness panel: the same checks as `ida-study check` (GET /api/admin/readiness),
// loaded once when the dashboard opens and again on "Check again". The https check is about the
// request this page made, so open the dashboard through the study's public address to check it.

/** @typedef {{name: string, level: "ok" | "warning" | "error", message: string, fix: string | null}} Check */

const KIND = { ok: "ok", warning: "warn", error: "bad" };

/**
 * One table row per check: level, name, what was found and how to fix it.
 * @param {Check[]} checks
 * @returns {HTMLTableRowElement[]}
 */
export function rows(checks) {
  return checks.map((c) => {
    const tr = document.createElement("tr");
    tr.dataset.check = c.name;
    tr.dataset.level = c.level;
    const level = document.createElement("td");
    const pill = document.createElement("span");
    pill.className = `pill ${KIND[c.level] || ""}`;
    pill.textContent = c.level;
    level.append(pill);
    const name = document.createElement("td");
    name.textContent = c.name;
    const what = document.createElement("td");
    what.textContent = c.message;
    if (c.fix) {
      const fix = document.createElement("div");
      fix.className = "hint";
      fix.textContent = `Fix: ${c.fix}`;
      what.append(fix);
    }
    tr.append(level, name, what);
    return tr;
  });
}

/**
 * A one-line verdict for the panel's heading.
 * @param {Check[]} checks
 */
export function verdict(checks) {
  const n = (/** @type {string} */ lvl) => checks.filter((c) => c.level === lvl).length;
  const word = n("error") ? "not ready" : n("warning") ? "ready, with warnings" : "ready";
  return `${word}: ${n("ok")} ok, ${n("warning")} warning(s), ${n("error")} error(s)`;
}

async function load() {
  const panel = /** @type {HTMLElement | null} */ (document.querySelector("#readiness-panel"));
  if (!panel) return;
  const status = /** @type {HTMLElement} */ (panel.querySelector("#readiness-verdict"));
  const tbody = /** @type {HTMLElement} */ (panel.querySelector("tbody"));
  status.textContent = "checking…";
  try {
    const res = await fetch("/api/admin/readiness", { cache: "no-store" });
    const data = await res.json().catch(() => ({}));
    if (!res.ok) throw new Error(data.error || data.detail || `HTTP ${res.status}`);
    tbody.replaceChildren(...rows(data.checks));
    status.textContent = verdict(data.checks);
    panel.dataset.exitCode = String(data.exit_code);
  } catch (err) {
    status.textContent = `the check failed: ${err instanceof Error ? err.message : err}`;
  }
}

if (typeof document !== "undefined") {
  document.querySelector("#readiness-again")?.addEventListener("click", () => { load(); });
  load();
}

// pinspect's commissioning page: plain JS, no build step. Reads the daemon's JSON API (service/web/server.py).
"use strict";
const $ = (sel) => document.querySelector(sel);
const fmt = (v, d = 3) => (typeof v === "number" ? v.toFixed(d) : v ?? "");

function cell(row, text, cls) {
  const td = row.insertCell();
  td.textContent = text;
  if (cls) td.className = cls;
  return td;
}

function fill(table, rows, render) {
  const body = table.tBodies[0];
  body.replaceChildren();
  for (const r of rows) render(body.insertRow(), r);
}

function renderLast(doc) {
  const last = doc.last;
  const pairs = last ? [
    ["result", `#${last.result_id} (tag ${last.tag})`],
    ["code", `${last.code_name} (${last.code})`],
    ["dx / dy / dθ", `${fmt(last.correction_dx_mm)} mm / ${fmt(last.correction_dy_mm)} mm / ${fmt(last.correction_dtheta_deg)} °`],
    ["match score", fmt(last.match_score)],
    ["WORST_PIN", fmt(last.worst_pin_score, 2)],
    ["failed pins", (last.failed_pins || []).join(", ") || "none"],
    ["checked pins", (last.checked_pins || []).join(", ") || "none"],  // PIN_CHECKED: the rest were not inspected
    ["cycle", `${fmt(last.cycle_ms, 1)} ms`],
    ["message", last.message || ""],
  ] : [["result", "none yet"]];
  fill($("#last-table"), pairs, (row, [k, v]) => {
    cell(row, k);
    cell(row, v, k === "code" ? (last && last.accept ? "accept" : "reject") : "").id = "last-" + k.split(" ")[0];
  });
  fill($("#history"), doc.history, (row, r) => {
    for (const v of [r.result_id, r.tag]) cell(row, v);
    cell(row, r.code_name, r.accept ? "accept" : "reject");
    for (const v of [fmt(r.correction_dx_mm), fmt(r.correction_dy_mm), fmt(r.correction_dtheta_deg), fmt(r.match_score), fmt(r.worst_pin_score, 2),
                     (r.failed_pins || []).join(","), fmt(r.cycle_ms, 1), (r.at || "").slice(11, 23)]) cell(row, v);
  });
  $("#counts").textContent = Object.entries(doc.counts).filter(([, n]) => n).map(([k, n]) => `${k} ${n}`).join(", ");
  const img = $("#overlay");
  if (doc.has_overlay && img.dataset.serial !== String(doc.serial)) {  // the overlay follows its result
    img.dataset.serial = doc.serial;
    img.onload = () => { document.body.dataset.overlaySerial = doc.serial; };
    img.src = `api/overlay.jpg?serial=${doc.serial}`;
  }
  document.body.dataset.serial = doc.serial;
}

async function followResults() {  // long poll: the server answers as soon as the results change
  let version = -1;
  for (;;) {
    try {
      const r = await fetch(version < 0 ? "api/results" : `api/results?after=${version}`);
      const doc = await r.json();
      if (doc.version !== version) { version = doc.version; renderLast(doc); }
    } catch (e) {
      await new Promise((ok) => setTimeout(ok, 1000));
    }
  }
}

async function refreshLive() {
  if ($("#live-on").checked) {
    try {
      const r = await fetch("api/live.jpg");
      if (r.ok) {
        const old = $("#live").src;
        $("#live").src = URL.createObjectURL(await r.blob());
        if (old.startsWith("blob:")) URL.revokeObjectURL(old);
        const e = JSON.parse(r.headers.get("X-Exposure"));
        $("#live-figures").textContent = `focus ${e.focus} (variance of the Laplacian, higher is sharper), ` +
          `mean grey ${e.mean}, clipped ${e.clipped_pct} %, ${r.headers.get("X-Age-Ms")} ms old`;
      }
    } catch (e) { /* the next tick tries again */ }
  }
  setTimeout(refreshLive, 500);  // 2 Hz; the server takes a frame only while the device is idle
}

async function refreshRegisters() {
  try {
    const regs = await (await fetch("api/registers")).json();
    fill($("#registers"), regs, (row, r) => {
      cell(row, r.address);
      cell(row, r.name);
      cell(row, r.bits ? `${r.value} [${r.bits.join(" ")}]` : (typeof r.value === "number" && !Number.isInteger(r.value) ? fmt(r.value, 4) : r.value));
      cell(row, r.content).className = "muted";
    });
  } catch (e) { /* next tick */ }
  setTimeout(refreshRegisters, 1000);
}

async function refreshDevice() {
  try {
    const d = await (await fetch("api/device")).json();
    $("#status-line").textContent = d.status_line;
    $("#actions").hidden = !d.actions;
    renderCapture(d.capture);
    fill($("#recipes"), d.recipes, (row, r) => {
      cell(row, `recipe ${r.number}${r.number === d.active_recipe ? " (active)" : ""}`);
      cell(row, r.part ? `part ${r.part}` : r.bundle);
      cell(row, r.min_score == null ? "bundle's min score" : `min score ${r.min_score}`);
    });
    fill($("#store"), d.store, (row, p) => {
      cell(row, p.part || p.error);
      cell(row, (p.versions || []).map((v) => `v${v.version} (tool ${v.tool_version}${v.version === p.active ? ", active" : ""})`).join(", "));
    });
    const rejects = await (await fetch("api/rejects")).json();
    const g = $("#gallery");
    g.replaceChildren();
    for (const r of rejects) {
      const a = document.createElement("a");
      a.href = `rejects/${r.overlay || r.image}`;
      const img = document.createElement("img");
      img.src = `rejects/${r.overlay || r.image}`;
      img.loading = "lazy";
      a.append(img, r.result ? `#${r.result.result_id} ${r.result.code_name}` : r.image);
      g.append(a);
    }
  } catch (e) { /* next tick */ }
  setTimeout(refreshDevice, 3000);
}

function renderCapture(c) {  // service/daemon/capture.py's doc(): idle, or the latest capture
  $("#capture-state").textContent = !c || c.state === "idle" ? "" :
    `capture ${c.state}: ${c.frames_saved} of ${c.frames_wanted} frames in ${c.dir}${c.error ? ": " + c.error : ""}`;
}

const actionBodies = {
  recipe: () => ({ recipe: Number($("#recipe-number").value) }),
  capture: () => ({ frames: Number($("#capture-frames").value), folder: $("#capture-folder").value }),
};

for (const b of document.querySelectorAll("#actions button")) {
  b.onclick = async () => {
    const body = JSON.stringify((actionBodies[b.dataset.action] || (() => ({})))());
    const r = await fetch(`api/action/${b.dataset.action}`, {
      method: "POST", body, headers: { "Authorization": "Bearer " + $("#token").value, "Content-Type": "application/json" },
    });
    const answer = r.ok ? await r.json() : null;
    if (answer && answer.capture) renderCapture(answer.capture);
    $("#action-result").textContent = r.ok ? `${b.dataset.action}: sent` : `${b.dataset.action}: ${r.status} ${await r.text()}`;
  };
}

followResults();
refreshLive();
refreshRegisters();
refreshDevice();

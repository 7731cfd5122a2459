// The station page: fixture cards and the history, kept current by the server's event stream.
"use strict";
(() => {
  const esc = Charts.esc, fmt = Charts.fmt;
  let client = "";
  const cards = {};
  const opInput = document.getElementById("operator");
  opInput.value = localStorage.getItem("compass-operator") || "";
  opInput.addEventListener("change", () => localStorage.setItem("compass-operator", opInput.value));

  async function post(name, verb, body = {}) {
    const r = await fetch(`/api/fixtures/${encodeURIComponent(name)}/${verb}`, {
      method: "POST", headers: {"Content-Type": "application/json"},
      body: JSON.stringify(Object.assign({client, operator: opInput.value}, body))});
    if (!r.ok) {
      const card = cards[name];
      if (card) { card.msg.textContent = await r.text(); card.msg.hidden = false; }
    }
    return r.ok;
  }

  function makeCard(fx) {
    const el = document.createElement("section");
    el.className = "card";
    el.dataset.fixture = fx.name;
    el.innerHTML = `<div class="top"><h3>Fixture ${esc(fx.name)} <small>${esc(fx.port)} \u00b7 ${esc(fx.stage)}</small></h3>
      <span class="ctl"><span class="who"></span><button class="take">Take</button><button class="release">Release</button></span></div>
      <div class="entry"><input class="serial" placeholder="scan or type the board's serial, Enter starts" autocomplete="off">
      <button class="start">Start</button><button class="abort">Abort</button></div>
      <div class="refused" hidden></div>
      <div class="body"><div class="liss"></div><div class="side">
      <div class="steps"></div><div class="bar"><div></div></div><div class="note"></div>
      <div class="prompt" hidden><span></span> <button class="turned">Turned</button></div>
      <div class="verdict" hidden></div><ul class="why"></ul><div class="facts"></div><div class="next" hidden></div>
      </div></div>`;
    const q = (s) => el.querySelector(s);
    const card = {el, serial: q(".serial"), start: q(".start"), abort: q(".abort"), take: q(".take"),
      release: q(".release"), who: q(".who"), msg: q(".refused"), liss: q(".liss"), steps: q(".steps"),
      bar: q(".bar div"), note: q(".note"), prompt: q(".prompt"), promptText: q(".prompt span"),
      turned: q(".turned"), verdict: q(".verdict"), why: q(".why"), facts: q(".facts"), next: q(".next"), fx};
    const start = () => { card.msg.hidden = true; post(fx.name, "start", {serial: card.serial.value}); };
    card.start.onclick = start;
    card.serial.addEventListener("keydown", (e) => { if (e.key === "Enter") start(); });
    card.abort.onclick = () => post(fx.name, "abort");
    card.take.onclick = () => post(fx.name, "claim");
    card.release.onclick = () => post(fx.name, "release");
    card.turned.onclick = () => post(fx.name, "turned");
    document.getElementById("fixtures").appendChild(el);
    cards[fx.name] = card;
    return card;
  }

  function renderFixture(fx) {
    const card = cards[fx.name] || makeCard(fx);
    card.fx = fx;
    const mine = fx.controller && fx.controller === client, free = !fx.controller, running = fx.state === "running";
    card.el.dataset.state = fx.state;
    card.who.textContent = mine ? `you control it (${fx.operator || "no name"})` : free ? "free" :
      `controlled by ${fx.operator || "another browser"}`;
    card.take.hidden = !free; card.release.hidden = !mine;
    card.serial.disabled = !(mine || free) || running;
    card.start.disabled = !(mine || free) || running;
    card.abort.disabled = !mine || !running;
    card.el.classList.toggle("watching", !mine && !free);
    // progress: the steps as chips, the current one's bar
    card.steps.innerHTML = fx.steps.map((s, i) => `<span class="${running && i < fx.step_index ? "done" : running && i === fx.step_index ? "now" : ""}">${esc(s)}</span>`).join("");
    const pct = fx.total ? 100 * fx.done / fx.total : 0;
    card.bar.style.width = `${running ? pct : fx.state === "done" ? 100 : 0}%`;
    // a step with a count of its own (36 capture steps) shows it; a fit or a judgement has none, not "0/1"
    card.note.textContent = running ? `${fx.step} ${fx.total > 1 ? `${fx.done}/${fx.total}` : ""} ${fx.note}` : "";
    card.prompt.hidden = !fx.prompt;
    card.promptText.textContent = fx.prompt;
    card.turned.disabled = !mine;
    card.liss.innerHTML = Charts.lissajous(fx.raw, fx.corrected, fx.strength, {label: `Lissajous, fixture ${fx.name}`, size: 250});
    card.msg.hidden = !(fx.state === "refused" && fx.message);
    if (fx.state === "refused") card.msg.textContent = fx.message;
    const shown = fx.state === "done";
    card.verdict.hidden = !shown;
    card.verdict.className = `verdict ${fx.verdict}`;
    card.verdict.textContent = shown ? fx.verdict : "";
    card.why.innerHTML = shown ? fx.failed.map((f) => `<li>${esc(f)}</li>`).join("") +
      (fx.error && fx.verdict !== "FAIL" ? `<li>${esc(fx.error)}</li>` : "") : "";
    card.facts.innerHTML = shown ? `board <b class="board">${esc(fx.serial)}</b> \u00b7 run ${fx.run_id}` +
      (fx.failed_step ? ` \u00b7 stopped in ${esc(fx.failed_step)}` : "") + ` \u00b7 calibration ${esc(fx.calibration_state)}` +
      (fx.report ? ` \u00b7 <a class="report" href="/reports/${encodeURIComponent(fx.report)}" target="_blank">board report</a>` : "") : "";
    card.next.hidden = !(shown || fx.state === "refused");
    card.next.textContent = fx.state === "refused" ? "Check the board, then scan its serial to try again." :
      (fx.verdict === "ERROR" ? "The station failed, not the board: check the fixture, then run the board again or scan the next one." :
        "Remove the board; place the next one and scan its serial.");
    if (shown && mine && document.activeElement !== card.serial) { card.serial.value = ""; }
  }

  function renderHistory(h) {
    const pct = (v) => v === null ? "-" : `${(100 * v).toFixed(1)} %`;
    const v = h.by_verdict;
    document.getElementById("tiles").innerHTML = [
      ["yield", `${pct(h.yield)}`, `${h.passed} of ${h.judged} judged`],
      ["first-pass yield", pct(h.first_pass_yield), `${h.boards} boards`],
      ["runs", h.runs, ""], ["PASS", v.PASS, ""], ["MARGINAL", v.MARGINAL, ""], ["FAIL", v.FAIL, ""],
      ["ERROR", v.ERROR, ""], ["ABORTED", v.ABORTED, ""]]
      .map(([k, n, s]) => `<div class="tile" data-tile="${esc(k)}">${esc(k)}<b>${esc(n)}</b><small>${esc(s)}</small></div>`).join("");
    document.getElementById("pareto").innerHTML = Charts.pareto(h.pareto);
    document.getElementById("charts").innerHTML = h.charts.map((c) => {
      const unit = c.unit ? ` ${c.unit}` : "";
      const lim = [c.low !== null ? `LSL ${fmt(c.low)}` : "", c.high !== null ? `USL ${fmt(c.high)}` : ""].filter(Boolean).join(", ");
      const cpk = c.cpk === null ? "Cpk - (no limits or no spread)" : `Cpk ${c.cpk.toFixed(2)} (n = ${c.n})`;
      return `<div class="mchart" data-measurement="${esc(c.name)}"><h4>${esc(c.label)} <small>${esc(c.name)}</small></h4>
        <div>mean ${fmt(c.mean)}${esc(unit)}, \u03c3 ${fmt(c.std, 3)}, ${esc(lim || "no limits")}; <b class="cpk">${esc(cpk)}</b>
        ${c.cpk_warning ? `<div class="warn">${esc(c.cpk_warning)}</div>` : ""}</div>
        ${Charts.histogram(c.histogram, c.low, c.high, {label: `histogram of ${c.name}`})}
        ${Charts.controlChart(c.series, c, {label: `control chart of ${c.name}`})}</div>`;
    }).join("");
    document.querySelector("#recent tbody").innerHTML = h.recent.map((r) =>
      `<tr class="${esc(r.verdict)}" data-run="${r.id}"><td data-label="run">${r.id}</td><td data-label="board">${esc(r.serial)}</td>
      <td data-label="fixture">${esc(r.fixture)}</td><td class="v" data-label="verdict">${esc(r.verdict)}</td>
      <td data-label="failed limits">${esc(r.failed.join("; "))}</td><td data-label="operator">${esc(r.operator)}</td>
      <td data-label="finished (UTC)">${esc(r.finished_utc)}</td></tr>`).join("");
  }

  const conn = document.getElementById("conn");
  const source = new EventSource("/events");
  source.addEventListener("hello", (e) => {
    const hello = JSON.parse(e.data);
    client = hello.client;
    document.getElementById("limits").textContent = `limits ${hello.limits_version}`;
    conn.textContent = "live"; conn.className = "up";
    for (const c of Object.values(cards)) renderFixture(c.fx);
  });
  source.addEventListener("fixture", (e) => renderFixture(JSON.parse(e.data)));
  source.addEventListener("history", (e) => renderHistory(JSON.parse(e.data)));
  // Ctrl-C on the server: "stopping" while running boards finish their step and are recorded (their verdicts
  // arrive as fixture events), then "stopped": the last verdicts stay on the page, nothing reconnects
  let stopped = false;
  source.addEventListener("station", (e) => {
    const s = JSON.parse(e.data);
    document.body.dataset.station = s.state;
    if (s.state === "stopping") {
      conn.textContent = "station stopping: no new boards"; conn.className = "down";
    } else if (s.state === "stopped") {
      stopped = true; source.close();
      conn.textContent = "station stopped"; conn.className = "stopped";
      for (const c of Object.values(cards)) { c.serial.disabled = true; c.start.disabled = true; c.abort.disabled = true; }
    }
  });
  source.onerror = () => {
    if (stopped) return;
    conn.textContent = "connection lost: reconnecting..."; conn.className = "down";
  };
})();

// The live capture page: projections, sphere, coverage cells, the running fit and its gates.
"use strict";
(() => {
  const esc = Charts.esc, fmt = Charts.fmt;
  let last = null, az = 30;
  function render(d) {
    last = d;
    document.getElementById("count").textContent = `${d.done}${d.total ? ` / ${d.total}` : ""} readings`;
    const st = d.state === "waiting" ? "waiting for the capture to start" : d.state === "capturing" ? `capturing... ${d.note || ""}` :
      `capture done${d.stopped ? `: ${d.stopped}` : ""}`;
    document.getElementById("status").textContent = st;
    document.body.dataset.state = d.state;
    const p = d.points, c = d.centre, has3 = d.dims === 3;
    const pick = (i, j) => p.map((v) => [v[i] - c[i], v[j] - c[j]]);
    const opts = (a, b) => ({size: 260, xlabel: `${a} A/m (from centre)`, ylabel: `${b} A/m`, label: `${a}-${b} projection`});
    document.getElementById("xy").innerHTML = Charts.lissajous(pick(0, 1), [], d.radius, opts("x", "y"));
    document.getElementById("xz").innerHTML = has3 ? Charts.lissajous(pick(0, 2), [], d.radius, opts("x", "z")) : "<p>x-z: this board has no z axis</p>";
    document.getElementById("yz").innerHTML = has3 ? Charts.lissajous(pick(1, 2), [], d.radius, opts("y", "z")) : "<p>y-z: this board has no z axis</p>";
    drawSphere();
    const on = new Set(d.cells);
    let cells = "";
    for (let i = 0; i < d.cell_count; i++) cells += `<div class="${on.has(i) ? "on" : ""}" title="cell ${i}">${i}</div>`;
    document.getElementById("cells").innerHTML = cells;
    document.getElementById("cells").style.gridTemplateColumns = `repeat(${has3 ? 8 : 12}, 1fr)`;
    document.getElementById("covtext").textContent = `${on.size} of ${d.cell_count} ${has3 ? "equal-area cells of the sphere" : "15\u00b0 sectors"}` +
      ` about ${d.fit.model ? "the fit's centre" : `the centre of a plain ${has3 ? "sphere" : "circle"} through the readings (until a fit is accepted)`}`;
    const f = d.fit;
    let text;
    if (f.model) {
      text = `<b class="fitok">${esc(f.model)}</b>: field ${fmt(f.field_strength)} A/m, offset (${f.offset.map((v) => fmt(v)).join(", ")}) A/m, residual ${fmt(100 * f.residual_rms, 3)} %, coverage ${fmt(100 * f.coverage, 3)} %, ${f.n_points} readings used, ${f.n_excluded} excluded` +
        `<br>soft-iron matrix: [${f.matrix.map((r) => `[${r.map((v) => fmt(v)).join(", ")}]`).join(", ")}]`;
    } else {
      text = f.refused ? `<span class="warn">${esc(f.refused)}</span>` : "no fit yet (too few readings)";
    }
    if (d.summary && d.summary.csv) text += `<br>written: ${esc(d.summary.csv)}, ${esc(d.summary.png || "")}`;
    document.getElementById("fit").innerHTML = text;
    renderWrite(d.write || {}, f);
    document.querySelector("#gates tbody").innerHTML = f.gates.map((g) =>
      `<tr><td>${esc(g.name)}</td><td>${fmt(g.value)}</td><td>${esc(g.rule)} ${fmt(g.threshold)}</td><td class="${g.passed ? "ok" : "no"}">${g.passed ? "yes" : "NO"}</td></tr>`).join("");
  }
  // once the capture is done and every gate passed: the calibration can be written into the board, with the
  // one-time code the terminal printed (someone at the station), as `cal write` would write it
  function renderWrite(w, f) {
    const box = document.getElementById("write");
    box.hidden = !w.offered;
    if (!w.offered) return;
    document.getElementById("writewhat").textContent = `Every gate passed (${f.model}). Write this calibration into board ` +
      `${w.board}: the same checks as 'compass-bench cal write' (another board's or an implausible record is refused), ` +
      `written atomically and read back.`;
    const moved = w.moved_gates || [];
    document.getElementById("moved").textContent = moved.length ? `Gates moved from their defaults: ` +
      moved.map((g) => `${g.name} ${fmt(g.value)} (default ${fmt(g.default)})`).join(", ") :
      "Every gate at its default (none moved).";
    document.getElementById("writebtn").disabled = !!w.done;
    document.getElementById("writecode").disabled = !!w.done;
    if (w.message) document.getElementById("writemsg").textContent = w.message;
  }
  document.getElementById("writebtn").onclick = async () => {
    const msg = document.getElementById("writemsg");
    msg.textContent = "writing...";
    const r = await fetch("/api/write", {method: "POST", headers: {"Content-Type": "application/json"},
      body: JSON.stringify({code: document.getElementById("writecode").value})});
    msg.textContent = r.ok ? (await r.json()).message : await r.text();
    msg.className = r.ok ? "note written" : "note refused";
  };
  function drawSphere() {
    if (!last) return;
    const d = last, canvas = document.getElementById("sphere");
    if (d.dims !== 3 || !d.radius) { canvas.getContext("2d").clearRect(0, 0, canvas.width, canvas.height); return; }
    Charts.sphere(canvas, d.points, d.centre, d.radius, az, 25);
  }
  setInterval(() => { if (last && last.state === "capturing") { az = (az + 3) % 360; drawSphere(); } }, 200);
  document.getElementById("stop").onclick = () => fetch("/api/stop", {method: "POST", headers: {"Content-Type": "application/json"}, body: "{}"});
  const conn = document.getElementById("conn");
  const source = new EventSource("/events");
  source.addEventListener("hello", () => { conn.textContent = "live"; conn.className = "up"; });
  source.addEventListener("capture", (e) => render(JSON.parse(e.data)));
  source.onerror = () => { conn.textContent = "connection lost: reconnecting..."; conn.className = "down"; };
})();

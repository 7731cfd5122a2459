// Small SVG charts for the compass-bench pages: no library, no network. Each function returns SVG text.
"use strict";
const Charts = (() => {
  const esc = (s) => String(s).replace(/[&<>"']/g, (c) => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c]));
  const fmt = (v, d = 4) => (v === null || v === undefined || !isFinite(v)) ? "-" : Number(v).toPrecision(d).replace(/\.?0+(e|$)/, "$1");
  function niceTicks(lo, hi, count) {
    if (!(hi > lo)) { hi = lo + 1; }
    const raw = (hi - lo) / count, mag = Math.pow(10, Math.floor(Math.log10(raw)));
    const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((s) => s >= raw) || raw;
    const out = [];
    for (let t = Math.ceil(lo / step) * step; t <= hi + step * 1e-9; t += step) out.push(Math.abs(t) < step * 1e-9 ? 0 : t);
    return out;
  }
  function frame(w, h, x0, x1, y0, y1, pad, opts) {
    const sx = (v) => pad.l + (v - x0) / (x1 - x0) * (w - pad.l - pad.r);
    const sy = (v) => h - pad.b - (v - y0) / (y1 - y0) * (h - pad.t - pad.b);
    let s = "";
    for (const t of niceTicks(x0, x1, opts.xticks || 5)) {
      s += `<line class="grid" x1="${sx(t)}" x2="${sx(t)}" y1="${pad.t}" y2="${h - pad.b}"/>`;
      if (!opts.noXLabels) s += `<text class="tick" x="${sx(t)}" y="${h - pad.b + 13}" text-anchor="middle">${esc(fmt(t, 3))}</text>`;
    }
    for (const t of niceTicks(y0, y1, opts.yticks || 4)) {
      s += `<line class="grid" x1="${pad.l}" x2="${w - pad.r}" y1="${sy(t)}" y2="${sy(t)}"/>`;
      s += `<text class="tick" x="${pad.l - 4}" y="${sy(t) + 4}" text-anchor="end">${esc(fmt(t, 3))}</text>`;
    }
    s += `<rect class="axes" x="${pad.l}" y="${pad.t}" width="${w - pad.l - pad.r}" height="${h - pad.t - pad.b}"/>`;
    return {sx, sy, s};
  }
  function svg(w, h, body, label) {
    return `<svg class="chart" viewBox="0 0 ${w} ${h}" width="100%" role="img" aria-label="${esc(label || "")}">${body}</svg>`;
  }
  // Lissajous: raw readings (grey dots), corrected (blue), the ideal circle of the fitted field and the centres.
  function lissajous(raw, corrected, strength, opts = {}) {
    const w = opts.size || 260, h = w, pad = {l: 34, r: 8, t: 8, b: 20};
    const all = raw.concat(corrected || []);
    let r = 1;
    for (const p of all) r = Math.max(r, Math.abs(p[0]), Math.abs(p[1]));
    if (strength) r = Math.max(r, strength);
    r *= 1.1;
    const f = frame(w, h, -r, r, -r, r, pad, {xticks: 4, yticks: 4});
    let s = f.s;
    s += `<line class="zero" x1="${f.sx(0)}" x2="${f.sx(0)}" y1="${pad.t}" y2="${h - pad.b}"/><line class="zero" x1="${pad.l}" x2="${w - pad.r}" y1="${f.sy(0)}" y2="${f.sy(0)}"/>`;
    if (strength) {
      const rx = f.sx(strength) - f.sx(0), ry = f.sy(0) - f.sy(strength);
      s += `<ellipse class="ideal" cx="${f.sx(0)}" cy="${f.sy(0)}" rx="${rx}" ry="${ry}"/>`;
    }
    for (const p of raw) s += `<circle class="raw" cx="${f.sx(p[0]).toFixed(1)}" cy="${f.sy(p[1]).toFixed(1)}" r="2.4"/>`;
    for (const p of corrected || []) s += `<circle class="corr" cx="${f.sx(p[0]).toFixed(1)}" cy="${f.sy(p[1]).toFixed(1)}" r="2.4"/>`;
    if (raw.length > 2) {
      const cx = raw.reduce((a, p) => a + p[0], 0) / raw.length, cy = raw.reduce((a, p) => a + p[1], 0) / raw.length;
      s += `<path class="centre" d="M${f.sx(cx) - 6} ${f.sy(cy)}h12M${f.sx(cx)} ${f.sy(cy) - 6}v12"/>`;
    }
    s += `<text class="axlabel" x="${w - pad.r - 2}" y="${f.sy(0) - 4}" text-anchor="end">${esc(opts.xlabel || "x A/m")}</text>`;
    s += `<text class="axlabel" x="${f.sx(0) + 4}" y="${pad.t + 10}">${esc(opts.ylabel || "y A/m")}</text>`;
    return svg(w, h, s, opts.label || "Lissajous diagram");
  }
  function limitLines(f, low, high, y0, y1, vertical) {
    let s = "";
    for (const [v, name] of [[low, "LSL"], [high, "USL"]]) {
      if (v === null || v === undefined) continue;
      if (vertical) s += `<line class="limit" x1="${f.sx(v)}" x2="${f.sx(v)}" y1="${f.sy(y0)}" y2="${f.sy(y1)}"/><text class="limtext" x="${f.sx(v) + 3}" y="${f.sy(y1) + 10}">${name}</text>`;
      else s += `<line class="limit" x1="${f.sx(y0)}" x2="${f.sx(y1)}" y1="${f.sy(v)}" y2="${f.sy(v)}"/><text class="limtext" x="${f.sx(y1) - 3}" y="${f.sy(v) - 3}" text-anchor="end">${name}</text>`;
    }
    return s;
  }
  function histogram(hist, low, high, opts = {}) {
    const w = opts.w || 300, h = opts.h || 150, pad = {l: 30, r: 8, t: 8, b: 20};
    const e = hist.edges, c = hist.counts, top = Math.max(1, ...c);
    const f = frame(w, h, e[0], e[e.length - 1], 0, top * 1.15, pad, {xticks: 4, yticks: 3});
    let s = f.s;
    c.forEach((n, i) => {
      if (n) s += `<rect class="bar" x="${f.sx(e[i]) + 0.5}" y="${f.sy(n)}" width="${Math.max(1, f.sx(e[i + 1]) - f.sx(e[i]) - 1)}" height="${f.sy(0) - f.sy(n)}"/>`;
    });
    s += limitLines(f, low, high, 0, top * 1.15, true);
    return svg(w, h, s, opts.label || "histogram");
  }
  function controlChart(series, ch, opts = {}) {
    const w = opts.w || 300, h = opts.h || 150, pad = {l: 40, r: 8, t: 8, b: 20};
    const vals = series.map((p) => p.value).concat([ch.low, ch.high, ch.ucl, ch.lcl].filter((v) => v !== null && v !== undefined));
    let lo = Math.min(...vals), hi = Math.max(...vals);
    if (!(hi > lo)) { lo -= 1; hi += 1; }
    const m = (hi - lo) * 0.08;
    const n = Math.max(2, series.length);
    const f = frame(w, h, 0.5, n + 0.5, lo - m, hi + m, pad, {xticks: 5, yticks: 4, noXLabels: false});
    let s = f.s;
    const hline = (v, cls, name) => (v === null || v === undefined) ? "" : `<line class="${cls}" x1="${pad.l}" x2="${w - pad.r}" y1="${f.sy(v)}" y2="${f.sy(v)}"/><text class="limtext" x="${w - pad.r - 3}" y="${f.sy(v) - 3}" text-anchor="end">${name}</text>`;
    s += hline(ch.mean, "mean", "mean") + hline(ch.ucl, "ucl", "+3\u03c3") + hline(ch.lcl, "ucl", "\u22123\u03c3");
    s += hline(ch.low, "limit", "LSL") + hline(ch.high, "limit", "USL");
    const pts = series.map((p, i) => `${f.sx(i + 1).toFixed(1)},${f.sy(p.value).toFixed(1)}`);
    if (pts.length > 1) s += `<polyline class="series" points="${pts.join(" ")}"/>`;
    series.forEach((p, i) => {
      const out = (ch.low !== null && p.value < ch.low) || (ch.high !== null && p.value > ch.high);
      s += `<circle class="${out ? "pt out" : "pt"}" cx="${f.sx(i + 1).toFixed(1)}" cy="${f.sy(p.value).toFixed(1)}" r="2.5"><title>run ${p.id} ${esc(p.serial)}: ${fmt(p.value)}</title></circle>`;
    });
    return svg(w, h, s, opts.label || "control chart");
  }
  function pareto(bars, opts = {}) {
    const w = opts.w || 560, rowh = 22, pad = {l: 190, r: 130, t: 6, b: 6};
    const h = pad.t + pad.b + rowh * Math.max(1, bars.length);
    const top = Math.max(1, ...bars.map((b) => b.count));
    let s = "";
    bars.forEach((b, i) => {
      const y = pad.t + i * rowh, bw = (w - pad.l - pad.r) * b.count / top;
      s += `<text class="tick" x="${pad.l - 6}" y="${y + 15}" text-anchor="end">${esc(b.label)}</text>`;
      s += `<rect class="bar fail" x="${pad.l}" y="${y + 3}" width="${bw}" height="${rowh - 6}"/>`;
      s += `<text class="tick" x="${pad.l + bw + 4}" y="${y + 15}">${b.count} (${b.cumulative_pct.toFixed(0)}% cum.)</text>`;
    });
    if (!bars.length) s += `<text class="tick" x="${pad.l}" y="18">no failed limits yet</text>`;
    return svg(w, h, s, "Pareto of failed limits");
  }
  // Points of 3-D readings seen from a direction (azimuth, elevation), on a canvas: nearer points drawn larger.
  function sphere(canvas, pts, centre, radius, azDeg, elDeg) {
    const ctx = canvas.getContext("2d"), W = canvas.width, H = canvas.height, R = Math.min(W, H) * 0.42;
    ctx.clearRect(0, 0, W, H);
    ctx.strokeStyle = "#bbb"; ctx.lineWidth = 1;
    ctx.beginPath(); ctx.arc(W / 2, H / 2, R, 0, 2 * Math.PI); ctx.stroke();
    const a = azDeg * Math.PI / 180, e = elDeg * Math.PI / 180;
    const proj = (v) => {
      const x = v[0] * Math.cos(a) - v[1] * Math.sin(a), y = v[0] * Math.sin(a) + v[1] * Math.cos(a), z = v[2];
      const y2 = y * Math.sin(e) + z * Math.cos(e), d = y * Math.cos(e) - z * Math.sin(e);
      return [W / 2 + x * R, H / 2 + y2 * R, d];
    };
    ctx.strokeStyle = "#ddd";
    for (let lat = -60; lat <= 60; lat += 30) {
      ctx.beginPath();
      for (let lon = 0; lon <= 360; lon += 10) {
        const la = lat * Math.PI / 180, lo = lon * Math.PI / 180;
        const p = proj([Math.cos(la) * Math.cos(lo), Math.cos(la) * Math.sin(lo), Math.sin(la)]);
        if (lon === 0) ctx.moveTo(p[0], p[1]); else ctx.lineTo(p[0], p[1]);
      }
      ctx.stroke();
    }
    const q = pts.map((p) => proj([(p[0] - centre[0]) / radius, (p[1] - centre[1]) / radius, ((p[2] || 0) - (centre[2] || 0)) / radius]));
    q.sort((u, v) => v[2] - u[2]);
    for (const p of q) {
      ctx.fillStyle = p[2] > 0 ? "rgba(120,120,120,0.5)" : "rgba(20,90,200,0.9)";
      ctx.beginPath(); ctx.arc(p[0], p[1], p[2] > 0 ? 2 : 3, 0, 2 * Math.PI); ctx.fill();
    }
  }
  return {esc, fmt, lissajous, histogram, controlChart, pareto, sphere, svg, frame};
})();

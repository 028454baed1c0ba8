// vpcalib annotate: the page. Plain JS + Canvas, no build step, no outside network.
// Image coordinates are OpenCV pixels (x right, y down, centre of the top-left pixel at 0, 0);
// on screen a pixel centre x lies at ox + (x + 0.5) * s.
"use strict";
(function () {
  const NAMES = ["wrist", "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip", "index_mcp", "index_pip", "index_dip",
    "index_tip", "middle_mcp", "middle_pip", "middle_dip", "middle_tip", "ring_mcp", "ring_pip", "ring_dip",
    "ring_tip", "little_mcp", "little_pip", "little_dip", "little_tip"];
  const FINGER_COLOURS = ["#ff5a5a", "#ff9d2e", "#ffe14a", "#43d66b", "#4aa8ff"];
  const BONES = [];
  for (let f = 0; f < 5; f++) {
    BONES.push([0, 1 + 4 * f]);
    for (let k = 1; k < 4; k++) BONES.push([4 * f + k, 4 * f + k + 1]);
  }
  const PALM = [[5, 9], [9, 13], [13, 17]];
  // a default open hand (units of 0.35 x the short side), wrist at the bottom
  const TEMPLATE = [[0, .5], [-.15, .38], [-.27, .25], [-.35, .12], [-.42, .02], [-.12, .05], [-.14, -.12],
    [-.15, -.22], [-.16, -.31], [0, .03], [0, -.16], [0, -.27], [0, -.36], [.11, .05], [.12, -.12], [.13, -.23],
    [.14, -.31], [.21, .09], [.23, -.04], [.25, -.12], [.26, -.19]];
  const PICK_CSS_PX = 9;
  const BAD_RESIDUAL_PX = 6;
  const $ = (id) => document.getElementById(id);
  const canvas = $("canvas");
  const ctx = canvas.getContext("2d");

  const vp = window.vp = {
    session: null, index: 0, images: {}, view: { s: 1, ox: 0, oy: 0 }, selected: 0, dirty: {},
    fits: {}, fitSeq: 0, fitDone: 0, fitPending: 0, overlay: true, mode: "hand", ready: false,
    lastError: "", saves: 0,
  };

  function photo() { return vp.session ? vp.session.photos[vp.index] : null; }
  function fingerOf(i) { return i === 0 ? -1 : Math.floor((i - 1) / 4); }
  function colourOf(i) { return i === 0 ? "#ffffff" : FINGER_COLOURS[fingerOf(i)]; }
  vp.toScreen = function (x, y) { const v = vp.view; return [v.ox + (x + 0.5) * v.s, v.oy + (y + 0.5) * v.s]; };
  vp.toImage = function (sx, sy) { const v = vp.view; return [(sx - v.ox) / v.s - 0.5, (sy - v.oy) / v.s - 0.5]; };
  function cssSize() { return [canvas.clientWidth, canvas.clientHeight]; }

  function setStatus(text, state) { const s = $("status"); s.textContent = text; s.dataset.state = state || "idle"; }

  async function api(path, body) {
    const opts = body === undefined ? {} : { method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify(body) };
    const r = await fetch(path, opts);
    let doc = {};
    try { doc = await r.json(); } catch (e) { doc = { error: "bad reply from the server (" + r.status + ")" }; }
    if (!r.ok) throw new Error(doc.error || ("HTTP " + r.status));
    return doc;
  }

  // ------------------------------------------------------------------ view

  function resize() {
    const [w, h] = cssSize(), dpr = window.devicePixelRatio || 1;
    canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr);
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  }
  function fitView() {
    const ph = photo(); if (!ph || !ph.size) return;
    const [w, h] = cssSize();
    const s = Math.min(w / ph.size[0], h / ph.size[1]);
    vp.view = { s: s, ox: (w - s * ph.size[0]) / 2, oy: (h - s * ph.size[1]) / 2 };
    draw();
  }
  vp.zoomAt = function (factor, sx, sy) {
    const [w, h] = cssSize();
    if (sx === undefined) { sx = w / 2; sy = h / 2; }
    const [x, y] = vp.toImage(sx, sy);
    vp.view.s *= factor;
    vp.view.ox = sx - (x + 0.5) * vp.view.s; vp.view.oy = sy - (y + 0.5) * vp.view.s;
    draw();
  };
  vp.centreOn = function (x, y) {   // keep the zoom, put image point (x, y) in the middle
    const [w, h] = cssSize();
    vp.view.ox = w / 2 - (x + 0.5) * vp.view.s; vp.view.oy = h / 2 - (y + 0.5) * vp.view.s; draw();
  };

  // ------------------------------------------------------------------ drawing

  function line(a, b) { ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke(); }
  function poly(pts) {
    ctx.beginPath(); pts.forEach((p, k) => { const q = vp.toScreen(p[0], p[1]); k ? ctx.lineTo(q[0], q[1]) : ctx.moveTo(q[0], q[1]); });
    ctx.stroke();
  }

  function draw() {
    const [w, h] = cssSize();
    ctx.fillStyle = "#111"; ctx.fillRect(0, 0, w, h);
    const ph = photo(); if (!ph) return;
    const img = vp.images[vp.index];
    const v = vp.view;
    if (img && img.complete && img.naturalWidth) {
      ctx.imageSmoothingEnabled = v.s < 2;
      ctx.drawImage(img, v.ox, v.oy, ph.size[0] * v.s, ph.size[1] * v.s);
    }
    if (!vp.overlay || ph.error) return;
    const fit = vp.fits[ph.name];
    if (fit && fit.neck && fit.neck.grid) {             // the fret grid
      ctx.lineWidth = 1; ctx.strokeStyle = "rgba(0,255,255,0.55)";
      fit.neck.grid.frets.forEach(poly);
      ctx.strokeStyle = "rgba(255,0,255,0.45)"; fit.neck.grid.strings.forEach(poly);
    }
    ph.neck_points.forEach((p, k) => {                  // marked neck points
      const q = vp.toScreen(p.xy_px[0], p.xy_px[1]);
      ctx.fillStyle = "#0ff"; ctx.strokeStyle = "#000"; ctx.lineWidth = 1;
      ctx.beginPath(); ctx.moveTo(q[0], q[1] - 6); ctx.lineTo(q[0] + 6, q[1]); ctx.lineTo(q[0], q[1] + 6);
      ctx.lineTo(q[0] - 6, q[1]); ctx.closePath(); ctx.fill(); ctx.stroke();
      ctx.fillStyle = "#0ff"; ctx.font = "11px sans-serif";
      ctx.fillText(p.kind === "nut_string" ? "s" + p.string : "f" + p.fret + (p.edge === "bass" ? "b" : "t"), q[0] + 7, q[1] - 6);
    });
    if (fit && fit.ok) {                                // the fitted hand, re-projected
      ctx.setLineDash([4, 3]); ctx.lineWidth = 1.5; ctx.strokeStyle = "rgba(255,255,255,0.8)";
      BONES.concat(PALM).forEach(([a, b]) => line(vp.toScreen(...fit.landmarks_px[a]), vp.toScreen(...fit.landmarks_px[b])));
      ctx.setLineDash([]);
    }
    const pts = ph.xy_px.map((p, i) => (ph.vis[i] && p ? vp.toScreen(p[0], p[1]) : null));
    ctx.lineWidth = 2.5;
    BONES.concat(PALM).forEach(([a, b]) => {
      if (!pts[a] || !pts[b]) return;
      ctx.strokeStyle = colourOf(b); ctx.setLineDash(ph.vis[a] === 1 || ph.vis[b] === 1 ? [5, 4] : []); line(pts[a], pts[b]);
    });
    ctx.setLineDash([]);
    pts.forEach((q, i) => {
      if (!q) return;
      ctx.beginPath(); ctx.arc(q[0], q[1], i === vp.selected ? 6 : 4, 0, 2 * Math.PI);
      ctx.fillStyle = ph.vis[i] === 1 ? "#000" : colourOf(i); ctx.fill();
      ctx.lineWidth = i === vp.selected ? 2.5 : 1; ctx.strokeStyle = i === vp.selected ? "#fff" : colourOf(i); ctx.stroke();
      const r = fit && fit.ok ? fit.residuals_px[i] : null;
      if (r !== null && r !== undefined && r > BAD_RESIDUAL_PX) {
        ctx.fillStyle = "#ff3030"; ctx.font = "bold 12px sans-serif"; ctx.fillText(r.toFixed(0) + " px", q[0] + 7, q[1] + 4);
        ctx.strokeStyle = "#ff3030"; ctx.lineWidth = 1; line(q, vp.toScreen(...fit.landmarks_px[i]));
      }
    });
  }

  // ------------------------------------------------------------------ panels

  function renderPanels() {
    const ph = photo(); if (!ph) return;
    $("photo-name").textContent = (vp.index + 1) + "/" + vp.session.photos.length + "  " + ph.name;
    const list = $("photo-list"); list.innerHTML = "";
    vp.session.photos.forEach((p, k) => {
      const li = document.createElement("li"); li.textContent = p.name + (p.chord ? " (" + p.chord + ")" : "");
      li.className = (k === vp.index ? "current " : "") + (p.error ? "error " : "") + (vp.dirty[p.name] ? "dirty" : "");
      li.onclick = () => show(k); list.appendChild(li);
    });
    $("chord").value = ph.chord;
    const err = $("photo-error"); err.hidden = !ph.error; err.textContent = ph.error;
    const sel = vp.selected, vis = ph.vis[sel];
    $("landmark").innerHTML = "";
    const d = document.createElement("div");
    d.textContent = sel + " " + NAMES[sel] + ": " + ["missing", "hidden", "visible"][vis] +
      (ph.xy_px[sel] ? " at (" + ph.xy_px[sel][0].toFixed(1) + ", " + ph.xy_px[sel][1].toFixed(1) + ") px" : "") +
      "  [source " + ph.source + "]";
    $("landmark").appendChild(d);
    if (ph.warning) { const wd = document.createElement("div"); wd.className = "bad"; wd.textContent = ph.warning; $("landmark").appendChild(wd); }
    const fit = vp.fits[ph.name];
    const info = $("fit-info"), tips = $("tips"), warns = $("warnings"), res = $("residuals");
    tips.innerHTML = ""; warns.innerHTML = ""; res.innerHTML = "";
    if (!fit) info.textContent = vp.fitPending ? "fitting…" : "—";
    else if (!fit.ok) info.textContent = "not fitted: " + fit.message;
    else {
      info.textContent = "RMS " + fit.rms_px.toFixed(2) + " px, " + fit.fit_ms.toFixed(0) + " ms" +
        (fit.camera_guessed ? " (camera guessed: no --camera)" : "") + (fit.outliers.length ? "; outliers: " + fit.outliers.join(", ") : "");
      fit.residuals_px.forEach((r, i) => {
        if (r === null) return;
        const li = document.createElement("li"); li.value = i; li.textContent = NAMES[i] + " " + r.toFixed(1);
        if (r > BAD_RESIDUAL_PX) li.className = "bad"; res.appendChild(li);
      });
      fit.fingertips.forEach((t) => {
        const tr = document.createElement("tr");
        tr.innerHTML = "<td></td><td></td><td></td>";
        tr.children[0].textContent = t.finger;
        tr.children[1].textContent = t.on_board ? "string " + t.string + " fret " + t.fret : "off the board";
        tr.children[2].textContent = t.expected_string ? "label: " + t.expected_string + "/" + t.expected_fret : "";
        if (t.warning) tr.className = "bad"; tips.appendChild(tr);
      });
    }
    (fit ? fit.warnings : []).forEach((w) => { const li = document.createElement("li"); li.className = "bad"; li.textContent = w; warns.appendChild(li); });
    $("neck-info").textContent = fit && fit.neck ? fit.neck.message : "";
    const nl = $("neck-list"); nl.innerHTML = "";
    ph.neck_points.forEach((p, k) => {
      const li = document.createElement("li");
      li.textContent = (p.kind === "nut_string" ? "string " + p.string + " at nut" : "fret " + p.fret + " " + p.edge) +
        " (" + p.xy_px[0].toFixed(0) + ", " + p.xy_px[1].toFixed(0) + ") ";
      const b = document.createElement("button"); b.textContent = "×";
      b.onclick = () => { ph.neck_points.splice(k, 1); edited(); }; li.appendChild(b); nl.appendChild(li);
    });
  }

  // ------------------------------------------------------------------ edits and the live fit

  function edited() {
    const ph = photo();
    vp.dirty[ph.name] = true;
    setStatus("unsaved changes", "dirty");
    requestFit();
    draw(); renderPanels();
  }

  function requestFit() {
    const ph = photo(); if (!ph || ph.error) return;
    const seq = ++vp.fitSeq;
    vp.fitPending++;
    const t0 = performance.now();
    api("/api/fit", { name: ph.name, xy_px: ph.xy_px, vis: ph.vis, chord: ph.chord, neck_points: ph.neck_points })
      .then((fit) => {
        fit.seq = seq;
        const old = vp.fits[ph.name];
        if (!old || !(old.seq > seq)) vp.fits[ph.name] = fit;
      })
      .catch((e) => { vp.fits[ph.name] = { ok: false, message: e.message, warnings: [], fingertips: [], seq: seq }; })
      .finally(() => {
        vp.fitPending--; vp.fitDone = Math.max(vp.fitDone, seq);
        draw(); renderPanels();
        requestAnimationFrame(() => requestAnimationFrame(() => { vp.lastFitScreenMs = performance.now() - t0; vp.lastFitSeq = seq; }));
      });
  }

  vp.save = async function () {
    const edits = {};
    for (const name in vp.dirty) {
      const p = vp.session.photos.find((q) => q.name === name);
      if (p) edits[name] = { xy_px: p.xy_px, vis: p.vis, chord: p.chord, neck_points: p.neck_points };
    }
    setStatus("saving…", "saving");
    try {
      const r = await api("/api/save", { edits: edits });
      vp.dirty = {}; vp.saves++;
      setStatus("saved " + r.written.map((w) => w.split("/").pop()).join(", "), "saved");
    } catch (e) {
      setStatus(e.message, "error"); showBanner(e.message);
    }
    renderPanels();
  };

  function showBanner(text) {
    $("banner").hidden = false; $("banner-text").textContent = text;
    $("fresh").hidden = !(vp.session && vp.session.load_error);
  }

  // ------------------------------------------------------------------ mouse

  let drag = null;
  function eventPos(e) { const r = canvas.getBoundingClientRect(); return [e.clientX - r.left, e.clientY - r.top]; }
  function nearest(sx, sy) {
    const ph = photo(); let best = -1, bd = PICK_CSS_PX;
    ph.xy_px.forEach((p, i) => {
      if (!ph.vis[i] || !p) return;
      const q = vp.toScreen(p[0], p[1]); const d = Math.hypot(q[0] - sx, q[1] - sy);
      if (d <= bd) { bd = d; best = i; }
    });
    return best;
  }
  canvas.addEventListener("mousedown", (e) => {
    const ph = photo(); if (!ph || ph.error) return;
    canvas.focus();
    const [sx, sy] = eventPos(e);
    if (vp.mode === "neck") {
      const [x, y] = vp.toImage(sx, sy);
      const kind = $("neck-kind").value, n = parseInt($("neck-num").value, 10) || 0;
      const pt = kind === "nut_string" ? { kind: "nut_string", string: Math.min(6, Math.max(1, n)), xy_px: [x, y] }
        : { kind: "fret_edge", fret: Math.max(0, n), edge: kind.split(":")[1], xy_px: [x, y] };
      ph.neck_points.push(pt);
      $("neck-num").value = kind === "nut_string" ? Math.max(1, n - 1) : n + 1;
      edited(); return;
    }
    const k = nearest(sx, sy);
    if (k >= 0) {
      vp.selected = k;
      drag = { kind: "point", i: k, sx: sx, sy: sy, x0: ph.xy_px[k][0], y0: ph.xy_px[k][1], moved: false };
    } else if (!ph.vis[vp.selected]) {                  // place the selected missing landmark
      const [x, y] = vp.toImage(sx, sy);
      ph.xy_px[vp.selected] = [x, y]; ph.vis[vp.selected] = 2; edited();
    } else {
      drag = { kind: "pan", sx: sx, sy: sy, ox: vp.view.ox, oy: vp.view.oy };
    }
    draw(); renderPanels();
  });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    const [sx, sy] = eventPos(e);
    if (drag.kind === "pan") { vp.view.ox = drag.ox + sx - drag.sx; vp.view.oy = drag.oy + sy - drag.sy; draw(); return; }
    const ph = photo();
    ph.xy_px[drag.i] = [drag.x0 + (sx - drag.sx) / vp.view.s, drag.y0 + (sy - drag.sy) / vp.view.s];
    drag.moved = true; draw();
  });
  window.addEventListener("mouseup", (e) => {
    if (!drag) return;
    const d = drag; drag = null;
    if (d.kind === "point" && d.moved) {
      const [sx, sy] = eventPos(e);
      photo().xy_px[d.i] = [d.x0 + (sx - d.sx) / vp.view.s, d.y0 + (sy - d.sy) / vp.view.s];
      edited();
    }
  });
  canvas.addEventListener("wheel", (e) => { e.preventDefault(); const [sx, sy] = eventPos(e); vp.zoomAt(e.deltaY < 0 ? 1.25 : 0.8, sx, sy); },
    { passive: false });

  // ------------------------------------------------------------------ keys

  function cycleVisibility() {
    const ph = photo(), i = vp.selected;
    const next = { 2: 1, 1: 0, 0: 2 }[ph.vis[i]];
    if (next === 2 && !ph.xy_px[i]) { setStatus("click where " + NAMES[i] + " is to place it", "idle"); return; }
    ph.vis[i] = next; if (next === 0) ph.xy_px[i] = null;
    edited();
  }
  vp.placeMissing = function () {
    const ph = photo(); if (!ph || ph.error) return;
    const u = 0.35 * Math.min(ph.size[0], ph.size[1]), cx = ph.size[0] / 2, cy = ph.size[1] / 2;
    let n = 0;
    TEMPLATE.forEach((t, i) => { if (!ph.vis[i]) { ph.xy_px[i] = [cx + u * t[0], cy + u * t[1]]; ph.vis[i] = 2; n++; } });
    if (n) edited();
  };
  document.addEventListener("keydown", (e) => {
    if (e.target.tagName === "INPUT" || e.target.tagName === "SELECT") return;
    const k = e.key;
    if (k === "n" || k === "ArrowRight") show(vp.index + 1);
    else if (k === "p" || k === "ArrowLeft") show(vp.index - 1);
    else if (k === "Tab" || k === "l") { vp.selected = (vp.selected + (e.shiftKey ? 20 : 1)) % 21; draw(); renderPanels(); }
    else if (k === "v") cycleVisibility();
    else if (k === "h") { vp.overlay = !vp.overlay; draw(); }
    else if (k === "+" || k === "=") vp.zoomAt(1.25);
    else if (k === "-") vp.zoomAt(0.8);
    else if (k === "0") fitView();
    else if (k === "t") vp.placeMissing();
    else if (k === "s") vp.save();
    else return;
    e.preventDefault();
  });

  // ------------------------------------------------------------------ photos

  function loadImage(k) {
    if (k < 0 || k >= vp.session.photos.length || vp.images[k] || vp.session.photos[k].error) return vp.images[k];
    const img = new Image();
    img.onload = () => { if (k === vp.index) draw(); };
    img.src = "/api/image/" + k;
    vp.images[k] = img; return img;
  }
  function show(k) {
    if (!vp.session) return;
    const n = vp.session.photos.length;
    vp.index = ((k % n) + n) % n;
    try { localStorage.setItem("vpcalib-annotate:" + vp.session.folder, String(vp.index)); } catch (e) { /* private mode */ }
    loadImage(vp.index); loadImage(vp.index + 1); loadImage(vp.index - 1);
    fitView(); renderPanels();
    const ph = photo();
    if (!vp.fits[ph.name] && !ph.error) requestFit();
  }

  async function start() {
    resize();
    try {
      vp.session = await api("/api/session");
      const c = await api("/api/chords");
      const dl = $("chord-list"); c.chords.forEach((id) => { const o = document.createElement("option"); o.value = id; dl.appendChild(o); });
    } catch (e) { showBanner("cannot load the session: " + e.message); return; }
    if (vp.session.load_error || vp.session.labels_error) showBanner(vp.session.labels_error || vp.session.load_error);
    let k = 0;
    try { k = parseInt(localStorage.getItem("vpcalib-annotate:" + vp.session.folder) || "0", 10) || 0; } catch (e) { k = 0; }
    show(Math.min(k, vp.session.photos.length - 1));
    vp.ready = true;
  }

  $("prev").onclick = () => show(vp.index - 1);
  $("next").onclick = () => show(vp.index + 1);
  $("zoom-in").onclick = () => vp.zoomAt(1.25);
  $("zoom-out").onclick = () => vp.zoomAt(0.8);
  $("zoom-fit").onclick = fitView;
  $("template").onclick = vp.placeMissing;
  $("save").onclick = vp.save;
  $("mode").onchange = (e) => { vp.mode = e.target.value; };
  $("neck-clear").onclick = () => { photo().neck_points = []; edited(); };
  $("chord").onchange = (e) => { photo().chord = e.target.value.trim(); edited(); };
  $("fresh").onclick = async () => {
    try {
      const r = await api("/api/fresh", {});
      vp.session = r.session; vp.fits = {}; vp.dirty = {};
      $("banner").hidden = true; setStatus("corrupt file kept as " + r.moved_to.split("/").pop(), "idle");
      show(vp.index);
    } catch (e) { showBanner(e.message); }
  };
  window.addEventListener("resize", () => { resize(); fitView(); });
  start();
})();

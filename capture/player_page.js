// raxel pattern player: the page a browser on the monitor's computer shows full screen.
//
// It draws each frame of the sequence 1:1 on the canvas (canvas pixels = frame pixels, CSS size =
// frame size / devicePixelRatio, no smoothing), never draws anything into a pattern, and reports
// its display measurements to the server on load and on every change; the server decides whether
// the page shows one device pixel per frame pixel (capture/player_server.py: check_display) and
// the page shows its verdict full screen when not. It long-polls the server for commands (a frame
// index or a flat grey level) and reports a command presented at the second animation frame after
// the draw, with performance.now(). The protocol is in capture/player_server.py's docstring;
// capture/headless_page.py speaks it too.
"use strict";

(function () {
  const canvas = document.getElementById("screen");
  const message = document.getElementById("message");
  const ctx = canvas.getContext("2d", { alpha: false });
  const CACHE_BYTES = 600e6;   // decoded bitmaps kept (4 bytes per pixel)
  const PREFETCH = 6;          // frames after the one shown, decoded ahead in display order (at most the cache less 2)
  let W = 0, H = 0, order = [], session = null, lastId = 0, problem = "not checked yet", ready = false;
  let loaded = 0;
  const blobs = new Map(), bitmaps = new Map();   // index -> Promise<Blob>, index -> Promise<ImageBitmap> (LRU)
  let cacheFrames = 4;

  function sleep(ms) { return new Promise((r) => setTimeout(r, ms)); }
  function frame() { return new Promise((r) => requestAnimationFrame(r)); }

  async function post(path, body) {
    const r = await fetch(path, { method: "POST", headers: { "Content-Type": "application/json" },
                                  body: JSON.stringify(body), cache: "no-store" });
    return { status: r.status, json: await r.json() };
  }

  function layout() {
    if (canvas.width !== W) canvas.width = W;
    if (canvas.height !== H) canvas.height = H;
    canvas.style.width = (W / devicePixelRatio) + "px";
    canvas.style.height = (H / devicePixelRatio) + "px";
  }

  function measure() {
    const r = canvas.getBoundingClientRect();
    return {
      screen: [screen.width, screen.height], inner: [window.innerWidth, window.innerHeight],
      device_pixel_ratio: window.devicePixelRatio,
      viewport_scale: window.visualViewport ? window.visualViewport.scale : 1,
      canvas: [r.left, r.top, r.width, r.height], canvas_pixels: [canvas.width, canvas.height],
      visible: document.visibilityState === "visible", fullscreen: !!document.fullscreenElement,
    };
  }

  function say(text, isProblem) {
    message.className = isProblem ? "problem" : "";
    message.innerHTML = "";
    const h = document.createElement("h1");
    h.textContent = isProblem ? "raxel player: the display is not 1:1 - the driver will not capture" : "raxel pattern player";
    message.appendChild(h);
    message.appendChild(document.createTextNode(text));
    message.style.display = "block";
  }

  function idle() {
    if (problem) {
      say(problem.split("; ").join("\n\n") + "\n\nClick the page or press a key for full screen (Esc leaves it).", true);
    } else if (!ready) {
      say(`${order.length} frames ${W}x${H}: display 1:1.\nDecoding frames: ${loaded} / ${order.length}.`, false);
    } else {
      say(`${order.length} frames ${W}x${H}: display 1:1, waiting for the driver.\n\n` +
          "Click the page or press a key for full screen (Esc leaves it).", false);
    }
  }

  function verdict(v) {
    const changed = v.problem !== problem;
    problem = v.problem;
    if (problem || changed) idle();
  }

  async function hello() {
    for (;;) {
      try {
        const seq = await (await fetch("sequence.json", { cache: "no-store" })).json();
        blobs.clear();   // a restarted server may serve other frames
        for (const p of bitmaps.values()) p.then((b) => b.close(), () => {});
        bitmaps.clear();
        W = seq.screen_size[0]; H = seq.screen_size[1];
        order = seq.frames.map((f) => f.index);
        cacheFrames = Math.max(PREFETCH + 2, Math.floor(CACHE_BYTES / (4 * W * H)));   // 18 at 3840x2160
        layout();
        const r = await post("page/hello", measure());
        session = r.json.session;
        lastId = 0;   // command ids are the session's
        verdict(r.json);
        return;
      } catch (e) {
        say("cannot reach the raxel player server; retrying...", true);
        await sleep(1000);
      }
    }
  }

  let reported = "";
  async function report() {
    if (!session) return;
    layout();
    reported = JSON.stringify(measure());
    try {
      const r = await post("page/status", { session, ...measure() });
      if (r.status === 200) verdict(r.json);
    } catch (e) { /* the poll loop reconnects */ }
  }

  function blob(i) {
    if (!blobs.has(i)) {
      blobs.set(i, fetch(`frames/${i}`).then((r) => {
        if (!r.ok) throw new Error(`frame ${i}: HTTP ${r.status}`);
        return r.blob();
      }));
    }
    return blobs.get(i);
  }

  function bitmap(i) {
    let p = bitmaps.get(i);
    if (p) {
      bitmaps.delete(i);   // most recently used goes last
    } else {
      p = blob(i).then((b) => createImageBitmap(b, { colorSpaceConversion: "none", premultiplyAlpha: "none" }));
    }
    bitmaps.set(i, p);
    while (bitmaps.size > cacheFrames) {
      const [oldest, q] = bitmaps.entries().next().value;
      bitmaps.delete(oldest);
      q.then((b) => b.close(), () => {});
    }
    return p;
  }

  async function preload() {
    // the compressed frames all, then the first ones decoded, with progress on the idle screen
    const todo = order.slice();
    const worker = async () => {
      while (todo.length) { const i = todo.shift(); await blob(i); loaded += 1; if (!problem && !lastId) idle(); }
    };
    await Promise.all([worker(), worker(), worker(), worker()]);
    await Promise.all(order.slice(0, PREFETCH + 1).map(bitmap));
    ready = true;
    if (!lastId) idle();
  }

  async function present(cmd) {
    const t0 = performance.now();
    let image = null;
    if (cmd.index !== null && cmd.index !== undefined) image = await bitmap(cmd.index);
    message.style.display = "none";
    ctx.imageSmoothingEnabled = false;
    if (image) {
      ctx.drawImage(image, 0, 0);
    } else {
      ctx.fillStyle = `rgb(${cmd.level}, ${cmd.level}, ${cmd.level})`;
      ctx.fillRect(0, 0, W, H);
    }
    const drawn = performance.now();
    await frame();   // the frame holding the draw is being produced
    await frame();   // ... and has been: report it
    const t = performance.now();
    await post("page/presented", { session, id: cmd.id, page_time_ms: t, draw_ms: drawn, fetch_ms: drawn - t0 });
    if (image) {
      const k = order.indexOf(cmd.index);
      order.slice(k + 1, k + 1 + PREFETCH).forEach(bitmap);
    }
  }

  async function loop() {
    for (;;) {
      let r;
      try {
        r = await fetch(`page/next?session=${session}&after=${lastId}`, { cache: "no-store" });
      } catch (e) {
        say("lost the raxel player server; reconnecting...", true);
        await sleep(1000);
        await hello();
        continue;
      }
      if (r.status === 410) {
        const j = await r.json();
        if (j.superseded) { say("another page took over the player; reload to take it back", true); return; }
        await hello();   // the server restarted
        continue;
      }
      if (r.status !== 200) { await sleep(500); continue; }
      const cmd = (await r.json()).command;
      if (!cmd) continue;
      lastId = cmd.id;
      try { await present(cmd); } catch (e) { say(`could not present: ${e}`, true); }
    }
  }

  function fullScreen() {
    keepAwake();
    if (!document.fullscreenElement && document.documentElement.requestFullscreen) {
      document.documentElement.requestFullscreen().catch(() => {});
    }
  }

  // keep the monitor from dimming or blanking during a capture (Screen Wake Lock API, where available:
  // a secure context such as http://127.0.0.1; otherwise the OS's screen blanking must be off)
  async function keepAwake() {
    try { if (navigator.wakeLock && document.visibilityState === "visible") await navigator.wakeLock.request("screen"); }
    catch (e) { /* not allowed here */ }
  }
  document.addEventListener("visibilitychange", keepAwake);
  keepAwake();

  window.addEventListener("resize", report);
  document.addEventListener("fullscreenchange", report);
  document.addEventListener("visibilitychange", report);
  if (window.visualViewport) window.visualViewport.addEventListener("resize", report);
  // a change whose event never came (or came while a report was lost) is still reported within a second
  setInterval(() => { if (session && JSON.stringify(measure()) !== reported) report(); }, 1000);
  document.addEventListener("click", fullScreen);
  document.addEventListener("keydown", fullScreen);
  window.addEventListener("pagehide", () => {
    if (session) navigator.sendBeacon("page/bye", JSON.stringify({ session }));
  });

  hello().then(() => { preload(); loop(); });
})();

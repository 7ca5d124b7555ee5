// Ajar's additions to viser's page (served at /ajar/ajar.js, linked by app.web): the camera stream's age.
//
// The server stamps the state banner (#ajar-banner, data-frame) with the wall time of the newest camera frame it
// sent. The age shown is now minus that stamp, on the server's clock: the offset between the two clocks is measured
// against GET /ajar/time (half the quickest round trip taken as the one-way delay), so a browser on another machine reads the
// same age. When the stream stalls -- the server, the network or this page -- the age keeps growing and turns red.
//
// It also pins the 3-D view's resolution to the screen's own (viser's fixedDpr, unless the address sets one). Left to
// itself viser lowers the resolution while the frame rate is low -- here, in Chromium's software WebGL, to 0.87 of the
// screen's within seconds of opening the free 3-D view, and lower with time -- which blurs the camera image the
// operator clicks on and changes the canvas size the browser reports. This runs as the page parses, before viser
// reads the address (app/web.py links it so).
(function () {
  "use strict";
  const params = new URLSearchParams(window.location.search);
  if (!params.has("fixedDpr")) {
    params.set("fixedDpr", String(window.devicePixelRatio || 1));
    history.replaceState(history.state, "", window.location.pathname + "?" + params + window.location.hash);
  }
})();

(function () {
  "use strict";
  const STALE_S = 1.0;
  let offset = 0.0; // server clock minus this browser's [s]
  let bestRoundTrip = Infinity; // the offset is taken from the quickest exchange so far (its error is at most half)

  async function syncClock() {
    try {
      const sent = Date.now() / 1000;
      const reply = await fetch("/ajar/time", { cache: "no-store" });
      const server = parseFloat(await reply.text());
      const received = Date.now() / 1000;
      if (isFinite(server) && received - sent < bestRoundTrip) {
        bestRoundTrip = received - sent;
        offset = server - (sent + received) / 2;
      }
    } catch (err) {
      // the server is gone: the age grows and says so
    }
  }

  function showAge() {
    const out = document.getElementById("ajar-age");
    const banner = document.getElementById("ajar-banner");
    if (!out) return;
    const stamp = banner ? parseFloat(banner.dataset.frame) : NaN;
    if (!isFinite(stamp)) {
      out.textContent = "stream: waiting for the first frame";
      return;
    }
    const age = Date.now() / 1000 + offset - stamp;
    out.textContent = "stream age " + Math.max(age, 0).toFixed(2) + " s";
    out.classList.toggle("ajar-stale", age > STALE_S);
    window.ajarStreamAge = age; // read by the browser tests and bench.app
  }

  // viser's warning that WebGL renders in software stays until closed; it is said once, then closed, so that the
  // notifications' corner stays free for the app's own (which close themselves).
  const WARNING_S = 8.0;
  const seenAt = new WeakMap();
  function closeSoftwareWarning() {
    for (const note of document.querySelectorAll(".mantine-Notification-root")) {
      if (!note.textContent.includes("Software WebGL")) continue;
      if (!seenAt.has(note)) seenAt.set(note, Date.now());
      if (Date.now() - seenAt.get(note) > WARNING_S * 1000) {
        const button = note.querySelector(".mantine-Notification-closeButton, button");
        if (button) button.click();
      }
    }
  }

  syncClock();
  setInterval(closeSoftwareWarning, 1000);
  setInterval(syncClock, 30000);
  setInterval(showAge, 200);
})();

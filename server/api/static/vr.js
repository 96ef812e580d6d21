// RaC WebXR teleoperation page: streams both controllers to /ws/teleop/{station} once per XR frame.
// Message schema: rac_core.teleop.TeleopMessage. Mapping (xr-standard gamepad): buttons[1] grip =
// clutch, buttons[0] trigger = gripper, buttons[4] A/X = correcting, buttons[5] B/Y = end intervention.
"use strict";

(function () {
  const BUTTON = { trigger: 0, grip: 1, ax: 4, by: 5 };

  function pressed(gamepad, index) {
    const b = gamepad && gamepad.buttons && gamepad.buttons[index];
    return !!(b && b.pressed);
  }

  function clamp01(v) {
    if (!Number.isFinite(v)) return 0;
    return Math.min(1, Math.max(0, v));
  }

  // One controller's part of a message, from an XR pose ({position, orientation}) and its gamepad.
  function controllerMessage(pose, gamepad) {
    const p = pose.position, q = pose.orientation;
    const trigger = gamepad && gamepad.buttons && gamepad.buttons[BUTTON.trigger];
    return {
      pose: { position: [p.x, p.y, p.z], quaternion: [q.x, q.y, q.z, q.w] },
      buttons: {
        grip: pressed(gamepad, BUTTON.grip),
        trigger: clamp01(trigger ? trigger.value : 0),
        a_x: pressed(gamepad, BUTTON.ax),
        b_y: pressed(gamepad, BUTTON.by),
      },
    };
  }

  function teleopMessage(seq, tClient, left, right) {
    return { type: "teleop", seq: seq, t_client: tClient, left: left || null, right: right || null };
  }

  const ui = {};
  const state = { ws: null, seq: 0, sent: 0, session: null, refSpace: null, gl: null, clutch: false,
                  releaseOnce: false };

  function setStatus(text, cls) {
    ui.status.textContent = text;
    ui.status.className = cls || "";
  }

  function showClutch(engaged) {
    state.clutch = !!engaged;
    ui.clutch.textContent = engaged ? "CLUTCH ENGAGED" : "CLUTCH RELEASED";
    ui.clutch.className = engaged ? "engaged" : "";
  }

  function socketUrl(station) {
    const scheme = location.protocol === "https:" ? "wss:" : "ws:";
    return scheme + "//" + location.host + "/ws/teleop/" + encodeURIComponent(station);
  }

  // the token travels in the handshake's Sec-WebSocket-Protocol offer, never in the URL (which
  // servers and proxies log); the server answers with "rac.v1" alone
  function socketProtocols(token) {
    return ["rac.v1", "rac.token." + token];
  }

  function openSocket(station, token) {
    return new Promise(function (resolve, reject) {
      const ws = new WebSocket(socketUrl(station), socketProtocols(token));
      ws.onopen = function () { ui.socket.textContent = "connected"; resolve(ws); };
      ws.onerror = function () { ui.socket.textContent = "error"; reject(new Error("websocket error")); };
      ws.onclose = function () {
        ui.socket.textContent = "closed";
        if (state.ws === ws) state.ws = null;  // (a newer socket may have replaced this one)
        showClutch(false);  // no link, no clutch: the station holds the arms once input stops
        if (state.session) setStatus("Connection to the station lost: exit VR and enter again.", "unavailable");
      };
      ws.onmessage = function (event) {
        let msg;
        try { msg = JSON.parse(event.data); } catch (e) { return; }
        if (msg.type === "ack") {
          showClutch(msg.clutch);
          ui.phase.textContent = msg.phase || "-";
        } else if (msg.type === "error") {
          setStatus("Station refused: " + msg.message, "unavailable");
          // not signed in, not this operator's station, no such station, the station not live (or
          // another headset took it over): nothing to stream to
          if ([401, 403, 404, 409].includes(msg.status) && state.session) state.session.end();
        }
      };
    });
  }

  function onXRFrame(time, frame) {
    const session = frame.session;
    session.requestAnimationFrame(onXRFrame);
    const parts = { left: null, right: null };
    for (const source of session.inputSources) {
      if (source.handedness !== "left" && source.handedness !== "right") continue;
      const space = source.gripSpace || source.targetRaySpace;
      const pose = space && frame.getPose(space, state.refSpace);
      if (!pose) continue;  // not tracked this frame: sent as null
      parts[source.handedness] = controllerMessage(pose.transform, source.gamepad);
      // after the headset recentred, one frame with the grips released re-latches the mapping
      if (state.releaseOnce) parts[source.handedness].buttons.grip = false;
    }
    if (parts.left || parts.right) state.releaseOnce = false;
    if (state.ws && state.ws.readyState === WebSocket.OPEN && (parts.left || parts.right)) {
      state.seq += 1;
      state.ws.send(JSON.stringify(teleopMessage(state.seq, Date.now() / 1000, parts.left, parts.right)));
      state.sent += 1;
      if (state.sent % 30 === 0) ui.sent.textContent = String(state.sent);
    }
    // the whole view shows the clutch: green while engaged, dark grey while released
    const gl = state.gl, layer = session.renderState.baseLayer;
    if (gl && layer) {
      gl.bindFramebuffer(gl.FRAMEBUFFER, layer.framebuffer);
      const linked = state.ws && state.ws.readyState === WebSocket.OPEN;
      if (!linked) gl.clearColor(0.6, 0.1, 0.1, 1.0);  // red: no connection to the station
      else if (state.clutch) gl.clearColor(0.1, 0.7, 0.3, 1.0);
      else gl.clearColor(0.15, 0.15, 0.15, 1.0);
      gl.clear(gl.COLOR_BUFFER_BIT);
    }
  }

  async function enterVR() {
    const station = ui.station.value.trim(), token = ui.token.value.trim();
    if (!/^[0-9]+$/.test(station) || !token) {
      setStatus("Enter the station id and your token first.", "unavailable");
      return;
    }
    sessionStorage.setItem("rac-token", token);
    ui.enter.disabled = true;  // one session (and one socket) at a time
    try {
      state.ws = await openSocket(station, token);
      state.seq = 0;
      const session = await navigator.xr.requestSession("immersive-vr", { requiredFeatures: ["local-floor"] });
      state.session = session;
      const canvas = document.createElement("canvas");
      state.gl = canvas.getContext("webgl", { xrCompatible: true });
      session.updateRenderState({ baseLayer: new XRWebGLLayer(session, state.gl) });
      state.refSpace = await session.requestReferenceSpace("local-floor");
      state.refSpace.addEventListener("reset", function () { state.releaseOnce = true; });
      session.addEventListener("end", function () {
        state.session = null;
        setStatus("VR session ended.", "ready");
        if (state.ws) state.ws.close();
        ui.enter.disabled = false;
      });
      setStatus("Streaming controllers to station " + station + ".", "ready");
      session.requestAnimationFrame(onXRFrame);
    } catch (err) {
      setStatus("Could not start VR: " + (err && err.message ? err.message : err), "unavailable");
      if (state.ws) state.ws.close();
      ui.enter.disabled = false;
    }
  }

  async function detect() {
    if (!("xr" in navigator) || !navigator.xr) {
      setStatus("WebXR not available in this browser: open this page in a VR headset's browser.", "unavailable");
      return false;
    }
    let ok = false;
    try {
      ok = await navigator.xr.isSessionSupported("immersive-vr");
    } catch (err) {
      ok = false;
    }
    if (!ok) {
      setStatus("WebXR not available: this browser has no immersive VR device.", "unavailable");
      return false;
    }
    setStatus("Ready: put the headset on and press Enter VR.", "ready");
    ui.enter.disabled = false;
    return true;
  }

  function init() {
    for (const id of ["station", "token", "enter", "status", "clutch", "socket", "sent", "phase"]) {
      ui[id] = document.getElementById(id);
    }
    const params = new URLSearchParams(location.search);
    ui.station.value = params.get("station") || "1";
    ui.token.value = sessionStorage.getItem("rac-token") || "";
    ui.enter.addEventListener("click", enterVR);
    showClutch(false);
    window.racVR.ready = detect();
  }

  window.racVR = { controllerMessage: controllerMessage, teleopMessage: teleopMessage, BUTTON: BUTTON,
                   socketUrl: socketUrl, socketProtocols: socketProtocols };
  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", init); else init();
})();

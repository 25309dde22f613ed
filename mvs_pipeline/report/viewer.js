// mvs-recon run report: a small WebGL viewer of the fused cloud, the mesh and the cameras.
// Written for this project, no external code; reads its data from the page itself:
//   <script type="application/json" id="mvs-viewer-meta">  array layout, bounds, view frame, texture
//   <script type="application/octet-stream" id="mvs-viewer-data">  base64 of one binary blob
// The "min point confidence" slider (when the cloud has calibrated confidences, stored sorted from the
// most confident down) draws only the points at or above its threshold: positions 0..400 map to
// 1 - 10^(-position / 100), so 100 = 0.9, 200 = 0.99, 300 = 0.999.
// Mouse: drag = rotate, right-drag or shift-drag = pan, wheel = zoom, double-click = reset.
// Touch: one finger rotates, two fingers zoom. With "#viewer-check" in the URL the first frame is
// read back and the number of drawn pixels lands in data-viewer-drawn (for headless tests); with the
// confidence slider, data-viewer-minconf holds "points shown:pixels drawn" of the cloud at threshold 0.99.
(function () {
  "use strict";
  var root = document.getElementById("mvs-viewer");
  if (!root) return;
  var msg = root.querySelector(".viewer-msg");

  function show(text) {
    msg.textContent = text;
    msg.style.display = "block";
  }

  function decode(b64) {
    var s = atob(b64.replace(/\s+/g, ""));
    var out = new Uint8Array(s.length);
    for (var i = 0; i < s.length; i++) out[i] = s.charCodeAt(i);
    return out.buffer;
  }

  // --- 4x4 matrices, column-major as WebGL wants them --------------------------------------------
  function perspective(fovy, aspect, near, far) {
    var f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0];
  }
  function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
  function add(a, b) { return [a[0] + b[0], a[1] + b[1], a[2] + b[2]]; }
  function scale(a, s) { return [a[0] * s, a[1] * s, a[2] * s]; }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
  function unit(a) { var n = Math.sqrt(dot(a, a)) || 1; return scale(a, 1 / n); }
  function lookAt(eye, target, up) {
    var z = unit(sub(eye, target)), x = unit(cross(up, z)), y = cross(z, x);
    return [x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
      -dot(x, eye), -dot(y, eye), -dot(z, eye), 1];
  }
  function mul(a, b) {
    var o = new Array(16);
    for (var c = 0; c < 4; c++)
      for (var r = 0; r < 4; r++) {
        var s = 0;
        for (var k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
        o[c * 4 + r] = s;
      }
    return o;
  }

  // --- GL helpers ----------------------------------------------------------------------------------
  function compile(gl, vs, fs) {
    function shader(type, src) {
      var s = gl.createShader(type);
      gl.shaderSource(s, src);
      gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error("shader: " + gl.getShaderInfoLog(s));
      return s;
    }
    var p = gl.createProgram();
    gl.attachShader(p, shader(gl.VERTEX_SHADER, vs));
    gl.attachShader(p, shader(gl.FRAGMENT_SHADER, fs));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error("program: " + gl.getProgramInfoLog(p));
    var loc = {};
    var n = gl.getProgramParameter(p, gl.ACTIVE_ATTRIBUTES);
    for (var i = 0; i < n; i++) { var a = gl.getActiveAttrib(p, i).name; loc[a] = gl.getAttribLocation(p, a); }
    n = gl.getProgramParameter(p, gl.ACTIVE_UNIFORMS);
    for (i = 0; i < n; i++) { var u = gl.getActiveUniform(p, i).name; loc[u] = gl.getUniformLocation(p, u); }
    return { program: p, loc: loc };
  }
  function buffer(gl, target, data) {
    var b = gl.createBuffer();
    gl.bindBuffer(target, b);
    gl.bufferData(target, data, gl.STATIC_DRAW);
    return b;
  }

  var PRECISION = "#ifdef GL_FRAGMENT_PRECISION_HIGH\nprecision highp float;\n#else\nprecision mediump float;\n#endif\n";
  var FLAT_VS = "attribute vec3 aPos; attribute vec3 aCol; uniform mat4 uMVP; uniform vec3 uLo; uniform vec3 uScale;" +
    "uniform float uSize; varying vec3 vCol;" +
    "void main(){ gl_Position = uMVP * vec4(uLo + aPos * uScale, 1.0); gl_PointSize = uSize; vCol = aCol; }";
  var FLAT_FS = PRECISION + "varying vec3 vCol; void main(){ gl_FragColor = vec4(vCol, 1.0); }";
  var MESH_VS = "attribute vec3 aPos; attribute vec3 aNrm; attribute vec3 aCol; attribute vec2 aUV;" +
    "uniform mat4 uMVP; uniform vec3 uLo; uniform vec3 uScale; varying vec3 vP; varying vec3 vN; varying vec3 vCol;" +
    "varying vec2 vUV; void main(){ vec3 p = uLo + aPos * uScale; vP = p; vN = aNrm; vCol = aCol; vUV = aUV;" +
    "gl_Position = uMVP * vec4(p, 1.0); }";
  var MESH_FS = PRECISION + "uniform sampler2D uTex; uniform float uMode; uniform vec3 uEye;" +
    "varying vec3 vP; varying vec3 vN; varying vec3 vCol; varying vec2 vUV;" +
    "void main(){ float c = abs(dot(normalize(vN), normalize(uEye - vP)));" +
    "vec3 base = uMode > 1.5 ? texture2D(uTex, vUV).rgb : (uMode > 0.5 ? vCol : vec3(0.78));" +
    "float shade = uMode > 1.5 ? 0.8 + 0.2 * c : 0.3 + 0.7 * c; gl_FragColor = vec4(base * shade, 1.0); }";

  function vertexNormals(pos, lo, sc, idx, n) {
    var nrm = new Float32Array(n * 3), p = new Float32Array(n * 3), i, k;
    for (i = 0; i < n; i++)
      for (k = 0; k < 3; k++) p[i * 3 + k] = lo[k] + pos[i * 3 + k] / 65535 * sc[k];
    for (i = 0; i < idx.length; i += 3) {
      var a = idx[i] * 3, b = idx[i + 1] * 3, c = idx[i + 2] * 3;
      var ux = p[b] - p[a], uy = p[b + 1] - p[a + 1], uz = p[b + 2] - p[a + 2];
      var vx = p[c] - p[a], vy = p[c + 1] - p[a + 1], vz = p[c + 2] - p[a + 2];
      var nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
      for (k = 0; k < 3; k++) {
        var j = idx[i + k] * 3;
        nrm[j] += nx; nrm[j + 1] += ny; nrm[j + 2] += nz;
      }
    }
    return nrm;  // the shader normalises
  }

  function start() {
    var meta = JSON.parse(document.getElementById("mvs-viewer-meta").textContent);
    var bin = decode(document.getElementById("mvs-viewer-data").textContent);
    function arr(name) {
      var a = meta.arrays[name];
      if (!a) return null;
      var T = { u8: Uint8Array, u16: Uint16Array, u32: Uint32Array, f32: Float32Array }[a.dtype];
      if (a.offset + a.length * T.BYTES_PER_ELEMENT > bin.byteLength) throw new Error("viewer data truncated at " + name);
      return new T(bin, a.offset, a.length);
    }
    var canvas = root.querySelector("canvas");
    var opts = { antialias: true, preserveDrawingBuffer: true };
    var gl = canvas.getContext("webgl", opts) || canvas.getContext("experimental-webgl", opts);
    if (!gl) {
      root.setAttribute("data-viewer-status", "no-webgl");
      show("This browser has no WebGL, so the 3D viewer is off; the static previews below show the results.");
      return;
    }
    var u32 = gl.getExtension("OES_element_index_uint");
    var flat = compile(gl, FLAT_VS, FLAT_FS), shaded = compile(gl, MESH_VS, MESH_FS);
    var up = meta.frame.up, front = meta.frame.front, right = unit(cross(front, up));
    var radius = meta.frame.radius, center = meta.frame.center;

    // geometry -------------------------------------------------------------------------------------
    var cloud = null, mesh = null, cams = null;
    if (meta.cloud) {
      cloud = { n: meta.cloud.count, shown: meta.cloud.count, lo: meta.cloud.lo, sc: meta.cloud.scale,
        conf: arr("cloud_conf"),
        pos: buffer(gl, gl.ARRAY_BUFFER, arr("cloud_pos")), col: buffer(gl, gl.ARRAY_BUFFER, arr("cloud_rgb")) };
    }
    if (meta.mesh) {
      var idx = arr("mesh_idx"), mpos = arr("mesh_pos"), nv = meta.mesh.vertices;
      if (idx instanceof Uint32Array && !u32) throw new Error("this WebGL lacks 32-bit indices");
      mesh = { n: idx.length, lo: meta.mesh.lo, sc: meta.mesh.scale, u32: idx instanceof Uint32Array,
        pos: buffer(gl, gl.ARRAY_BUFFER, mpos),
        nrm: buffer(gl, gl.ARRAY_BUFFER, vertexNormals(mpos, meta.mesh.lo, meta.mesh.scale, idx, nv)),
        col: meta.arrays.mesh_rgb ? buffer(gl, gl.ARRAY_BUFFER, arr("mesh_rgb")) : null,
        uv: meta.arrays.mesh_uv ? buffer(gl, gl.ARRAY_BUFFER, arr("mesh_uv")) : null,
        idx: buffer(gl, gl.ELEMENT_ARRAY_BUFFER, idx), tex: null };
    }
    if (meta.cameras) {
      cams = { n: meta.cameras.count * 16, pos: buffer(gl, gl.ARRAY_BUFFER, arr("cam_lines")),
        col: buffer(gl, gl.ARRAY_BUFFER, arr("cam_rgb")) };
    }

    // controls --------------------------------------------------------------------------------------
    var ui = {
      cloud: root.querySelector("[name=cloud]"), mesh: root.querySelector("[name=mesh]"),
      cams: root.querySelector("[name=cameras]"), shading: root.querySelector("[name=shading]"),
      size: root.querySelector("[name=pointsize]"), reset: root.querySelector("[name=reset]"),
      minconf: root.querySelector("[name=minconf]"), minconfValue: root.querySelector("[name=minconf-value]")
    };

    // points at or above the slider's threshold: the first k of the sorted confidences (binary search)
    function threshold() {
      var pos = ui.minconf ? parseFloat(ui.minconf.value) : 0;
      return pos <= 0 ? 0 : 1 - Math.pow(10, -pos / 100);
    }
    function applyThreshold() {
      if (!cloud || !cloud.conf || !ui.minconf) return;
      var t = threshold(), q = Math.floor(t * 65535 + 1e-9), lo = 0, hi = cloud.n;  // q as the values are stored
      while (lo < hi) {
        var mid = (lo + hi) >> 1;
        if (cloud.conf[mid] >= q) lo = mid + 1; else hi = mid;
      }
      cloud.shown = lo;
      if (ui.minconfValue) ui.minconfValue.textContent = t.toFixed(t >= 0.999 ? 5 : 4) + " (" + lo + " of " + cloud.n + " points)";
      root.setAttribute("data-viewer-shown", lo);
    }
    ui.cloud.disabled = !cloud; ui.mesh.disabled = !mesh; ui.cams.disabled = !cams;
    ui.cloud.checked = !!cloud && !mesh; ui.mesh.checked = !!mesh; ui.cams.checked = !!cams;
    if (mesh) {
      var modes = [];
      if (mesh.uv && meta.texture) modes.push(["2", "texture"]);
      if (mesh.col) modes.push(["1", "vertex colours"]);
      modes.push(["0", "grey (shape)"]);
      ui.shading.innerHTML = "";
      modes.forEach(function (m) {
        var o = document.createElement("option");
        o.value = m[0]; o.textContent = m[1]; ui.shading.appendChild(o);
      });
    } else {
      ui.shading.disabled = true;
    }

    var view = {};
    function reset() {
      view.target = center.slice();
      view.yaw = 0; view.pitch = 20 * Math.PI / 180;
      view.dist = meta.frame.distance;
    }
    reset();

    function eye() {
      var dir = add(scale(add(scale(front, Math.cos(view.yaw)), scale(right, Math.sin(view.yaw))), Math.cos(view.pitch)),
        scale(up, Math.sin(view.pitch)));
      return add(view.target, scale(dir, view.dist));
    }

    var pending = false;
    function redraw() {
      if (!pending) { pending = true; requestAnimationFrame(function () { pending = false; draw(); }); }
    }

    function resize() {
      var dpr = window.devicePixelRatio || 1, w = Math.max(1, Math.round(canvas.clientWidth * dpr)),
        h = Math.max(1, Math.round(canvas.clientHeight * dpr));
      if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    }

    function bindFlat(obj, lo, sc, type, normalized) {
      gl.useProgram(flat.program);
      gl.bindBuffer(gl.ARRAY_BUFFER, obj.pos);
      gl.enableVertexAttribArray(flat.loc.aPos);
      gl.vertexAttribPointer(flat.loc.aPos, 3, type, normalized, 0, 0);
      gl.bindBuffer(gl.ARRAY_BUFFER, obj.col);
      gl.enableVertexAttribArray(flat.loc.aCol);
      gl.vertexAttribPointer(flat.loc.aCol, 3, gl.UNSIGNED_BYTE, true, 0, 0);
      gl.uniform3fv(flat.loc.uLo, lo);
      gl.uniform3fv(flat.loc.uScale, sc);
    }

    function draw() {
      resize();
      gl.viewport(0, 0, canvas.width, canvas.height);
      gl.clearColor(0.96, 0.97, 0.976, 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.enable(gl.DEPTH_TEST);
      var e = eye(), near = Math.max(view.dist * 0.01, radius * 1e-4), far = view.dist + radius * 20;
      var mvp = mul(perspective(45 * Math.PI / 180, canvas.width / canvas.height, near, far), lookAt(e, view.target, up));
      for (var a = 0; a < 4; a++) gl.disableVertexAttribArray(a);
      if (mesh && ui.mesh.checked) {
        gl.useProgram(shaded.program);
        var L = shaded.loc;
        gl.bindBuffer(gl.ARRAY_BUFFER, mesh.pos);
        gl.enableVertexAttribArray(L.aPos);
        gl.vertexAttribPointer(L.aPos, 3, gl.UNSIGNED_SHORT, true, 0, 0);
        gl.bindBuffer(gl.ARRAY_BUFFER, mesh.nrm);
        gl.enableVertexAttribArray(L.aNrm);
        gl.vertexAttribPointer(L.aNrm, 3, gl.FLOAT, false, 0, 0);
        if (L.aCol !== undefined) {
          if (mesh.col) {
            gl.bindBuffer(gl.ARRAY_BUFFER, mesh.col);
            gl.enableVertexAttribArray(L.aCol);
            gl.vertexAttribPointer(L.aCol, 3, gl.UNSIGNED_BYTE, true, 0, 0);
          } else { gl.disableVertexAttribArray(L.aCol); gl.vertexAttrib3f(L.aCol, 0.78, 0.78, 0.78); }
        }
        if (L.aUV !== undefined) {
          if (mesh.uv) {
            gl.bindBuffer(gl.ARRAY_BUFFER, mesh.uv);
            gl.enableVertexAttribArray(L.aUV);
            gl.vertexAttribPointer(L.aUV, 2, gl.UNSIGNED_SHORT, true, 0, 0);
          } else { gl.disableVertexAttribArray(L.aUV); gl.vertexAttrib2f(L.aUV, 0, 0); }
        }
        var mode = parseFloat(ui.shading.value || "0");
        if (mode > 1.5 && !mesh.tex) mode = mesh.col ? 1 : 0;  // texture still loading
        gl.activeTexture(gl.TEXTURE0);
        gl.bindTexture(gl.TEXTURE_2D, mesh.tex || blank);
        gl.uniform1i(L.uTex, 0);
        gl.uniform1f(L.uMode, mode);
        gl.uniform3fv(L.uEye, e);
        gl.uniform3fv(L.uLo, mesh.lo);
        gl.uniform3fv(L.uScale, mesh.sc);
        gl.uniformMatrix4fv(L.uMVP, false, mvp);
        gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, mesh.idx);
        gl.drawElements(gl.TRIANGLES, mesh.n, mesh.u32 ? gl.UNSIGNED_INT : gl.UNSIGNED_SHORT, 0);
        for (a = 0; a < 4; a++) gl.disableVertexAttribArray(a);
      }
      if (cloud && ui.cloud.checked) {
        bindFlat(cloud, cloud.lo, cloud.sc, gl.UNSIGNED_SHORT, true);
        gl.uniform1f(flat.loc.uSize, parseFloat(ui.size.value) * (window.devicePixelRatio || 1));
        gl.uniformMatrix4fv(flat.loc.uMVP, false, mvp);
        gl.drawArrays(gl.POINTS, 0, cloud.shown);
        for (a = 0; a < 4; a++) gl.disableVertexAttribArray(a);
      }
      if (cams && ui.cams.checked) {
        bindFlat(cams, [0, 0, 0], [1, 1, 1], gl.FLOAT, false);
        gl.uniform1f(flat.loc.uSize, 1);
        gl.uniformMatrix4fv(flat.loc.uMVP, false, mvp);
        gl.drawArrays(gl.LINES, 0, cams.n);
        for (a = 0; a < 4; a++) gl.disableVertexAttribArray(a);
      }
    }

    // a grey 1x1 texture until the atlas has loaded
    var blank = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, blank);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGB, 1, 1, 0, gl.RGB, gl.UNSIGNED_BYTE, new Uint8Array([200, 200, 200]));
    if (mesh && mesh.uv && meta.texture) {
      var img = new Image();
      img.onload = function () {
        var t = gl.createTexture(), pot = (img.width & (img.width - 1)) === 0 && (img.height & (img.height - 1)) === 0;
        gl.bindTexture(gl.TEXTURE_2D, t);
        gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, true);  // OBJ/atlas convention: v = 0 is the bottom row
        gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGB, gl.RGB, gl.UNSIGNED_BYTE, img);
        gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, false);
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
        if (pot) {
          gl.generateMipmap(gl.TEXTURE_2D);
          gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.LINEAR_MIPMAP_LINEAR);
        } else {
          gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
        }
        mesh.tex = t;
        root.setAttribute("data-viewer-texture", img.width + "x" + img.height);
        redraw();
      };
      img.onerror = function () { show("The texture of the mesh could not be decoded; showing vertex colours."); };
      img.src = meta.texture;
    }

    // interaction -----------------------------------------------------------------------------------
    var pointers = {}, last = null, pinch = null;
    canvas.addEventListener("contextmenu", function (ev) { ev.preventDefault(); });
    canvas.addEventListener("pointerdown", function (ev) {
      try { canvas.setPointerCapture(ev.pointerId); } catch (err) { /* synthetic or finished pointer */ }
      pointers[ev.pointerId] = [ev.clientX, ev.clientY];
      last = { x: ev.clientX, y: ev.clientY, pan: ev.button === 2 || ev.shiftKey };
      pinch = null;
    });
    canvas.addEventListener("pointermove", function (ev) {
      if (!pointers[ev.pointerId]) return;
      pointers[ev.pointerId] = [ev.clientX, ev.clientY];
      var ids = Object.keys(pointers);
      if (ids.length === 2) {
        var p = pointers[ids[0]], q = pointers[ids[1]], d = Math.hypot(p[0] - q[0], p[1] - q[1]);
        if (pinch) view.dist *= pinch / Math.max(d, 1);
        pinch = d;
        redraw();
        return;
      }
      if (!last) return;
      var dx = ev.clientX - last.x, dy = ev.clientY - last.y;
      last.x = ev.clientX; last.y = ev.clientY;
      if (last.pan) {
        var e = eye(), fwd = unit(sub(view.target, e)), r = unit(cross(fwd, up)), u = cross(r, fwd);
        var k = view.dist * 0.0015;
        view.target = add(view.target, add(scale(r, -dx * k), scale(u, dy * k)));
      } else {
        view.yaw -= dx * 0.006;
        view.pitch = Math.max(-1.55, Math.min(1.55, view.pitch + dy * 0.006));
      }
      redraw();
    });
    function release(ev) { delete pointers[ev.pointerId]; last = null; pinch = null; }
    canvas.addEventListener("pointerup", release);
    canvas.addEventListener("pointercancel", release);
    canvas.addEventListener("wheel", function (ev) {
      ev.preventDefault();
      view.dist *= Math.exp(Math.max(-1, Math.min(1, ev.deltaY * 0.0015)));
      redraw();
    }, { passive: false });
    canvas.addEventListener("dblclick", function () { reset(); redraw(); });
    ui.reset.addEventListener("click", function () { reset(); redraw(); });
    [ui.cloud, ui.mesh, ui.cams, ui.shading, ui.size].forEach(function (el) {
      el.addEventListener("input", redraw);
      el.addEventListener("change", redraw);
    });
    if (ui.minconf) {
      ["input", "change"].forEach(function (type) {
        ui.minconf.addEventListener(type, function () { applyThreshold(); redraw(); });
      });
      applyThreshold();
    }
    window.addEventListener("resize", redraw);

    draw();  // the first frame at once, so that a page dump or screenshot already has it
    if (location.hash.indexOf("viewer-check") >= 0) selfCheck();
    root.setAttribute("data-viewer-status", "ok");

    // Headless checks: drawn pixels of the first frame and of each layer alone, and whether a drag
    // and a wheel event (synthetic, through the same handlers) change the picture.
    function selfCheck() {
      var w = gl.drawingBufferWidth, h = gl.drawingBufferHeight, px = new Uint8Array(w * h * 4);
      function frame() {
        draw();
        gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
        var drawn = 0, sum = 0;
        for (var i = 0; i < px.length; i += 4) {
          if (Math.abs(px[i] - 245) + Math.abs(px[i + 1] - 247) + Math.abs(px[i + 2] - 249) > 12) drawn++;
          sum = (sum * 31 + px[i] + 7 * px[i + 1] + 13 * px[i + 2]) % 1000000007;
        }
        return { drawn: drawn, sum: sum };
      }
      var first = frame();
      root.setAttribute("data-viewer-drawn", first.drawn);
      root.setAttribute("data-viewer-pixels", w * h);
      var rect = canvas.getBoundingClientRect();
      root.setAttribute("data-viewer-rect", [rect.left + window.scrollX, rect.top + window.scrollY, rect.width,
        rect.height].map(Math.round).join(","));
      var boxes = [["mesh", ui.mesh, mesh], ["cloud", ui.cloud, cloud], ["cameras", ui.cams, cams]];
      var saved = boxes.map(function (b) { return b[1].checked; }), layers = [];
      boxes.forEach(function (b) {
        if (!b[2]) return;
        boxes.forEach(function (o) { o[1].checked = o === b; });
        layers.push(b[0] + ":" + frame().drawn);
      });
      boxes.forEach(function (b, i) { b[1].checked = saved[i]; });
      root.setAttribute("data-viewer-layers", layers.join(","));
      if (ui.minconf && cloud && cloud.conf) {  // the cloud alone at slider position 200 (threshold 0.99)
        var was = ui.minconf.value;
        boxes.forEach(function (o) { o[1].checked = o[0] === "cloud"; });
        ui.minconf.value = "200"; applyThreshold();
        var slid = frame();
        root.setAttribute("data-viewer-minconf", cloud.shown + ":" + slid.drawn);
        ui.minconf.value = was; applyThreshold();
        boxes.forEach(function (b, i) { b[1].checked = saved[i]; });
      }
      var x = rect.left + rect.width / 2, y = rect.top + rect.height / 2;
      function pointer(type, dx) {
        canvas.dispatchEvent(new PointerEvent(type, { pointerId: 7, clientX: x + dx, clientY: y, button: 0,
          buttons: 1, bubbles: true }));
      }
      pointer("pointerdown", 0); pointer("pointermove", 80); pointer("pointerup", 80);
      var rotated = frame();
      canvas.dispatchEvent(new WheelEvent("wheel", { deltaY: 300, clientX: x, clientY: y, bubbles: true, cancelable: true }));
      var zoomed = frame();
      root.setAttribute("data-viewer-interaction", "rotate:" + (rotated.sum !== first.sum ? 1 : 0) +
        ",zoom:" + (zoomed.sum !== rotated.sum ? 1 : 0));
      reset();
      frame();
    }
  }
  try {
    start();
  } catch (e) {
    root.setAttribute("data-viewer-status", "error: " + (e && e.message ? e.message : e));
    show("The 3D viewer failed: " + (e && e.message ? e.message : e) + ". The static previews below still show the results.");
    console.error("mvs-recon viewer: " + (e && e.stack ? e.stack : e));
  }
})();

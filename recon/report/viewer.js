// recon's offline 3D viewer, in a Y-up frame centred on the model at unit scale; drag to orbit, wheel
// to zoom. #viewer-data holds base64 arrays: xyz (Float32) with rgb (Uint8) of points, cams (Float32
// camera centres) and, for the textured mesh, mesh-xyz (Uint16 over the box mesh-box, JSON [lo, hi]),
// mesh-uv (Uint16 over [0, 1]), mesh-index (Uint16, per chunk) and mesh-chunks (JSON [atlas, first
// vertex, first index, index count]) drawing from the <img class="viewer-atlas"> atlases.
// The mesh needs WebGL2; without it (or without a mesh) the points are drawn on a 2D canvas.
(function () {
  const holder = document.getElementById("viewer-data");
  let canvas = document.getElementById("viewer-canvas");
  if (!holder || !canvas) return;
  const decode = (b64, Type) => {
    const bin = atob(b64 || ""), bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    return new Type(bytes.buffer);
  };
  const cams = decode(holder.dataset.cams, Float32Array);
  let yaw = 0.0, pitch = 0.35, zoom = 1.0;

  function countDrawn(pixels, mode) {
    let drawn = 0;
    for (let i = 0; i < pixels.length; i += 4) if (pixels[i] < 250 || pixels[i + 1] < 250 || pixels[i + 2] < 250) drawn++;
    document.body.dataset.viewerPixels = String(drawn);
    document.body.dataset.viewerMode = mode;
  }

  function meshViewer() {
    if (!holder.dataset.meshIndex) return null;
    const gl = canvas.getContext("webgl2", { preserveDrawingBuffer: true });
    if (!gl) return null;
    const xyz = decode(holder.dataset.meshXyz, Uint16Array), uv = decode(holder.dataset.meshUv, Uint16Array);
    const index = decode(holder.dataset.meshIndex, Uint16Array), chunks = JSON.parse(holder.dataset.meshChunks);
    const box = JSON.parse(holder.dataset.meshBox);
    const compile = (type, text) => { const s = gl.createShader(type); gl.shaderSource(s, text); gl.compileShader(s); return s; };
    const program = gl.createProgram();
    gl.attachShader(program, compile(gl.VERTEX_SHADER, `#version 300 es
      uniform mat4 mvp; uniform vec3 lo; uniform vec3 size; in vec3 position; in vec2 uv; out vec2 tex;
      void main() {
        tex = vec2(uv.x, 1.0 - uv.y);
        gl_Position = mvp * vec4(lo + position * size, 1.0);
        gl_PointSize = 6.0;
      }`));
    gl.attachShader(program, compile(gl.FRAGMENT_SHADER, `#version 300 es
      precision mediump float; uniform sampler2D atlas; uniform vec4 solid; in vec2 tex; out vec4 colour;
      void main() { colour = solid.a > 0.0 ? solid : texture(atlas, tex); }`));
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS)) {
      console.log("viewer: " + gl.getProgramInfoLog(program));
      return null;
    }
    gl.useProgram(program);
    const buffer = data => {
      const b = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, b);
      gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW);
      return b;
    };
    const meshVertices = buffer(xyz), meshUv = buffer(uv);
    const elements = gl.createBuffer();
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, elements);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, index, gl.STATIC_DRAW);
    const camBuffer = buffer(cams);
    const textures = Array.from(document.querySelectorAll("img.viewer-atlas")).map(img => {
      const t = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_2D, t);
      gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGB, gl.RGB, gl.UNSIGNED_BYTE, img);
      gl.generateMipmap(gl.TEXTURE_2D);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.LINEAR_MIPMAP_LINEAR);
      return t;
    });
    const mvp = gl.getUniformLocation(program, "mvp"), solid = gl.getUniformLocation(program, "solid");
    const lo = gl.getUniformLocation(program, "lo"), size = gl.getUniformLocation(program, "size");
    const position = gl.getAttribLocation(program, "position"), texcoord = gl.getAttribLocation(program, "uv");
    gl.enable(gl.DEPTH_TEST);
    return function draw() {
      const w = canvas.width, h = canvas.height, d = 3.0 / zoom, f = 1 / Math.tan(0.4);
      const cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
      // view = translate(0, 0, -d) · rotateX(pitch) · rotateY(yaw); projection: perspective, near 0.05
      const view = [cy, sp * sy, -cp * sy, 0, 0, cp, sp, 0, sy, -sp * cy, cp * cy, 0, 0, 0, -d, 1];
      const n = 0.05, far = d + 10, a = (far + n) / (n - far), b = 2 * far * n / (n - far);
      const proj = [f * h / w, 0, 0, 0, 0, f, 0, 0, 0, 0, a, -1, 0, 0, b, 0];
      const m = new Float32Array(16);
      for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) {
        let s = 0;
        for (let k = 0; k < 4; k++) s += proj[k * 4 + r] * view[c * 4 + k];
        m[c * 4 + r] = s;
      }
      gl.viewport(0, 0, w, h);
      gl.clearColor(1, 1, 1, 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.uniformMatrix4fv(mvp, false, m);
      gl.uniform4f(solid, 0, 0, 0, 0);
      gl.uniform3f(lo, box[0], box[1], box[2]);
      gl.uniform3f(size, box[3] - box[0], box[4] - box[1], box[5] - box[2]);
      gl.enableVertexAttribArray(position);
      gl.enableVertexAttribArray(texcoord);
      for (const [atlas, firstVertex, firstIndex, count] of chunks) {
        gl.bindTexture(gl.TEXTURE_2D, textures[atlas]);
        gl.bindBuffer(gl.ARRAY_BUFFER, meshVertices);
        gl.vertexAttribPointer(position, 3, gl.UNSIGNED_SHORT, true, 0, firstVertex * 6);
        gl.bindBuffer(gl.ARRAY_BUFFER, meshUv);
        gl.vertexAttribPointer(texcoord, 2, gl.UNSIGNED_SHORT, true, 0, firstVertex * 4);
        gl.drawElements(gl.TRIANGLES, count, gl.UNSIGNED_SHORT, firstIndex * 2);
      }
      if (cams.length) {  // camera centres: plain floats, red
        gl.uniform4f(solid, 0.82, 0, 0, 1);
        gl.uniform3f(lo, 0, 0, 0);
        gl.uniform3f(size, 1, 1, 1);
        gl.disableVertexAttribArray(texcoord);
        gl.bindBuffer(gl.ARRAY_BUFFER, camBuffer);
        gl.vertexAttribPointer(position, 3, gl.FLOAT, false, 0, 0);
        gl.drawArrays(gl.POINTS, 0, cams.length / 3);
      }
      const pixels = new Uint8Array(w * h * 4);
      gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, pixels);
      countDrawn(pixels, "textured mesh");
    };
  }

  function pointViewer() {
    if (canvas.getContext("2d") === null) {  // the canvas holds a WebGL context that failed: a fresh one
      const fresh = canvas.cloneNode(false);
      canvas.replaceWith(fresh);
      canvas = fresh;
    }
    const xyz = decode(holder.dataset.xyz, Float32Array), rgb = decode(holder.dataset.rgb, Uint8Array);
    const ctx = canvas.getContext("2d");
    return function draw() {
      const w = canvas.width, h = canvas.height, s = 0.45 * Math.min(w, h) * zoom;
      ctx.fillStyle = "#ffffff";
      ctx.fillRect(0, 0, w, h);
      const cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
      const project = (x, y, z) => {  // the mesh viewer's rotation, orthographic: [u, v, nearness]
        const x1 = cy * x + sy * z, z1 = -sy * x + cy * z;
        return [w / 2 + s * x1, h / 2 - s * (cp * y - sp * z1), sp * y + cp * z1];
      };
      const n = xyz.length / 3, order = new Array(n), depth = new Float32Array(n);
      const px = new Float32Array(n), py = new Float32Array(n);
      for (let i = 0; i < n; i++) {
        const [u, v, z] = project(xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]);
        px[i] = u; py[i] = v; depth[i] = z; order[i] = i;
      }
      order.sort((a, b) => depth[a] - depth[b]);  // the farthest first
      for (const i of order) {
        ctx.fillStyle = "rgb(" + rgb[3 * i] + "," + rgb[3 * i + 1] + "," + rgb[3 * i + 2] + ")";
        ctx.fillRect(px[i], py[i], 2, 2);
      }
      ctx.fillStyle = "#d00000";
      for (let i = 0; i < cams.length / 3; i++) {
        const [u, v] = project(cams[3 * i], cams[3 * i + 1], cams[3 * i + 2]);
        ctx.fillRect(u - 3, v - 3, 6, 6);
      }
      countDrawn(ctx.getImageData(0, 0, w, h).data, "points");
    };
  }

  function start() {
    const draw = meshViewer() || pointViewer();
    let dragging = null;
    canvas.addEventListener("mousedown", e => { dragging = [e.clientX, e.clientY]; });
    window.addEventListener("mouseup", () => { dragging = null; });
    window.addEventListener("mousemove", e => {
      if (!dragging) return;
      yaw += (e.clientX - dragging[0]) * 0.01;
      pitch = Math.max(-1.5, Math.min(1.5, pitch + (e.clientY - dragging[1]) * 0.01));
      dragging = [e.clientX, e.clientY]; draw();
    });
    canvas.addEventListener("wheel", e => { e.preventDefault(); zoom *= e.deltaY < 0 ? 1.1 : 1 / 1.1; draw(); });
    draw();
  }
  if (document.readyState === "complete") start(); else window.addEventListener("load", start);
})();

// recon's offline 3D viewer: points (and camera centres) drawn on a 2D canvas; drag to orbit,
// wheel to zoom. Data: base64 Float32 xyz (centred, unit scale) and Uint8 rgb, in #viewer-data.
(function () {
  const holder = document.getElementById("viewer-data");
  const canvas = document.getElementById("viewer-canvas");
  if (!holder || !canvas) return;
  const decode = (b64, Type) => {
    const bin = atob(b64), bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    return new Type(bytes.buffer);
  };
  const xyz = decode(holder.dataset.xyz, Float32Array);
  const rgb = decode(holder.dataset.rgb, Uint8Array);
  const cams = holder.dataset.cams ? decode(holder.dataset.cams, Float32Array) : new Float32Array(0);
  const ctx = canvas.getContext("2d");
  let yaw = 0.6, pitch = -0.5, zoom = 1.0;
  function draw() {
    const w = canvas.width, h = canvas.height, s = 0.45 * Math.min(w, h) * zoom;
    ctx.fillStyle = "#ffffff";
    ctx.fillRect(0, 0, w, h);
    const cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
    const n = xyz.length / 3, order = new Array(n), depth = new Float32Array(n);
    const px = new Float32Array(n), py = new Float32Array(n);
    for (let i = 0; i < n; i++) {
      const x = xyz[3 * i], y = xyz[3 * i + 1], z = xyz[3 * i + 2];
      const x1 = cy * x + sy * z, z1 = -sy * x + cy * z;
      const y2 = cp * y - sp * z1, z2 = sp * y + cp * z1;
      px[i] = w / 2 + s * x1; py[i] = h / 2 + s * y2; depth[i] = z2; order[i] = i;
    }
    order.sort((a, b) => depth[b] - depth[a]);
    for (const i of order) {
      ctx.fillStyle = "rgb(" + rgb[3 * i] + "," + rgb[3 * i + 1] + "," + rgb[3 * i + 2] + ")";
      ctx.fillRect(px[i], py[i], 2, 2);
    }
    ctx.fillStyle = "#d00000";
    for (let i = 0; i < cams.length / 3; i++) {
      const x = cams[3 * i], y = cams[3 * i + 1], z = cams[3 * i + 2];
      const x1 = cy * x + sy * z, z1 = -sy * x + cy * z, y2 = cp * y - sp * z1;
      ctx.fillRect(w / 2 + s * x1 - 3, h / 2 + s * y2 - 3, 6, 6);
    }
    const pixels = ctx.getImageData(0, 0, w, h).data;
    let drawn = 0;
    for (let i = 0; i < pixels.length; i += 4) if (pixels[i] < 250 || pixels[i + 1] < 250 || pixels[i + 2] < 250) drawn++;
    document.body.dataset.viewerPixels = String(drawn);
  }
  let dragging = null;
  canvas.addEventListener("mousedown", e => { dragging = [e.clientX, e.clientY]; });
  window.addEventListener("mouseup", () => { dragging = null; });
  window.addEventListener("mousemove", e => {
    if (!dragging) return;
    yaw += (e.clientX - dragging[0]) * 0.01; pitch += (e.clientY - dragging[1]) * 0.01;
    dragging = [e.clientX, e.clientY]; draw();
  });
  canvas.addEventListener("wheel", e => { e.preventDefault(); zoom *= e.deltaY < 0 ? 1.1 : 1 / 1.1; draw(); });
  draw();
})();

"""The page's styles and scripts (sortable tables, the 3D view) and the vendored three.js r170
(``eval/assets/``, MIT), inlined as text."""

from __future__ import annotations

from pathlib import Path

ASSETS = Path(__file__).resolve().parent.parent / "assets"
THREE_VERSION = "0.170.0"

_CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:0 auto;max-width:1400px;padding:0 16px 40px;color:#222}
h1{margin:16px 0 4px} h2{border-bottom:2px solid #ddd;padding-top:12px} nav a{margin-right:12px}
table{border-collapse:collapse;margin:6px 0} td,th{border:1px solid #ddd;padding:2px 6px;text-align:left;
vertical-align:top} table.kv th{background:#f6f6f6;font-weight:600} .cols{display:flex;gap:24px;flex-wrap:wrap}
.cols>div{flex:1;min-width:320px} .missing{background:#fff4e5;border-left:4px solid #f0a030;padding:6px 10px;
margin:8px 0} code{background:#f3f3f3;padding:1px 4px} img.plot{max-width:100%} img.view{max-width:640px;
width:100%;image-rendering:pixelated} th.sortable{cursor:pointer;background:#eef} th.sorted-asc::after{content:" ▲"}
th.sorted-desc::after{content:" ▼"} .gallery{display:flex;flex-wrap:wrap;gap:8px} figure{margin:0}
.gallery img{height:128px;image-rendering:pixelated} img.spiral{max-width:100%;image-rendering:pixelated}
#view3d-canvas{width:100%;max-width:960px;border:1px solid #ccc;background:#fafafa;display:block}
.note,.hint{color:#666} td.name{white-space:nowrap}
"""


_TABLE_JS = """
(function(){
  function sortTable(table, col, asc){
    var tb = table.tBodies[0], rows = Array.prototype.slice.call(tb.rows);
    rows.sort(function(a, b){
      var x = a.cells[col].getAttribute('data-value'), y = b.cells[col].getAttribute('data-value');
      if (x === null) { x = a.cells[col].textContent; y = b.cells[col].textContent;
        return asc ? x.localeCompare(y) : y.localeCompare(x); }
      var fx = x === '' ? NaN : parseFloat(x), fy = y === '' ? NaN : parseFloat(y);
      if (isNaN(fx) && isNaN(fy)) return 0; if (isNaN(fx)) return 1; if (isNaN(fy)) return -1;
      return asc ? fx - fy : fy - fx;
    });
    rows.forEach(function(r){ tb.appendChild(r); });
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function(th, i){
      th.classList.remove('sorted-asc', 'sorted-desc');
      if (i === col) th.classList.add(asc ? 'sorted-asc' : 'sorted-desc');
    });
    table.setAttribute('data-sorted', col + (asc ? ' asc' : ' desc'));
  }
  document.querySelectorAll('table.sortable-table').forEach(function(t){
    var ths = t.tHead.rows[0].cells;
    Array.prototype.forEach.call(ths, function(th, i){
      th.classList.add('sortable');
      th.addEventListener('click', function(){ sortTable(t, i, !th.classList.contains('sorted-asc')); });
    });
    var c = parseInt(t.getAttribute('data-sort') || '0', 10);
    if (c > 0) sortTable(t, c, true);  // worst first: lowest PSNR on top
  });
})();
"""


_VIEW_JS = """
(function(){
  var dataEl = document.getElementById('scene-data');
  if (!dataEl) return;
  var status = document.getElementById('view3d-status');
  function blobURL(text){ return URL.createObjectURL(new Blob([text], {type: 'text/javascript'})); }
  function b64(s, Type){ var bin = atob(s), u = new Uint8Array(bin.length);
    for (var i = 0; i < bin.length; i++) u[i] = bin.charCodeAt(i); return new Type(u.buffer); }
  var threeURL = blobURL(document.getElementById('three-js').textContent);
  var orbitSrc = document.getElementById('orbit-js').textContent.replace(/from\\s*['"]three['"]/g,
    "from '" + threeURL + "'");
  Promise.all([import(threeURL), import(blobURL(orbitSrc))]).then(function(mods){
    var THREE = mods[0], OrbitControls = mods[1].OrbitControls, data = JSON.parse(dataEl.textContent);
    var canvas = document.getElementById('view3d-canvas'), renderer;
    try { renderer = new THREE.WebGLRenderer({canvas: canvas, antialias: true, preserveDrawingBuffer: true}); }
    catch (e) { status.textContent = 'WebGL is not available in this browser: ' + e.message; return; }
    renderer.setPixelRatio(window.devicePixelRatio || 1);
    var scene = new THREE.Scene(); scene.background = new THREE.Color(0xf4f4f8);
    var up = new THREE.Vector3().fromArray(data.up || [0, 0, 1]).normalize();
    var target = new THREE.Vector3().fromArray(data.target), r = data.radius;
    var camera = new THREE.PerspectiveCamera(40, canvas.width / canvas.height, r * 0.01, r * 100);
    camera.up.copy(up);
    var side = Math.abs(up.z) < 0.9 ? new THREE.Vector3(0, 0, 1) : new THREE.Vector3(1, 0, 0);
    var dir = new THREE.Vector3().crossVectors(up, side).normalize().multiplyScalar(0.8)
      .add(up.clone().multiplyScalar(0.5)).add(side.clone().multiplyScalar(0.6)).normalize();
    camera.position.copy(target).add(dir.multiplyScalar(r * 2.8));
    scene.add(new THREE.HemisphereLight(0xffffff, 0x888888, 1.6));
    var light = new THREE.DirectionalLight(0xffffff, 1.4); camera.add(light); light.position.set(0.3, 1, 0.5);
    scene.add(camera);
    var mesh = null, cams = null, shaded = null, flat = null;
    if (data.mesh) {
      var g = new THREE.BufferGeometry();
      g.setAttribute('position', new THREE.BufferAttribute(b64(data.mesh.positions, Float32Array), 3));
      g.setIndex(new THREE.BufferAttribute(b64(data.mesh.faces,
        data.mesh.index_bits === 16 ? Uint16Array : Uint32Array), 1));
      var vc = !!data.mesh.colors;
      if (vc) {
        var c8 = b64(data.mesh.colors, Uint8Array), cf = new Float32Array(c8.length);
        for (var i = 0; i < c8.length; i++) { var s = c8[i] / 255;  // sRGB -> linear
          cf[i] = s <= 0.04045 ? s / 12.92 : Math.pow((s + 0.055) / 1.055, 2.4); }
        g.setAttribute('color', new THREE.BufferAttribute(cf, 3));
      }
      g.computeVertexNormals();
      shaded = new THREE.MeshLambertMaterial({vertexColors: vc, color: vc ? 0xffffff : 0xb0b0c0,
                                              side: THREE.DoubleSide});
      flat = new THREE.MeshBasicMaterial({vertexColors: vc, color: vc ? 0xffffff : 0xb0b0c0,
                                          side: THREE.DoubleSide});
      mesh = new THREE.Mesh(g, shaded); scene.add(mesh);
    }
    if (data.cameras) {
      var cg = new THREE.BufferGeometry();
      cg.setAttribute('position', new THREE.BufferAttribute(b64(data.cameras.segments, Float32Array), 3));
      cams = new THREE.LineSegments(cg, new THREE.LineBasicMaterial({color: 0xd03030}));
      scene.add(cams);
    }
    var controls = new OrbitControls(camera, canvas);
    controls.target.copy(target); controls.update();
    function render(){ renderer.render(scene, camera); }
    function resize(){ var w = canvas.clientWidth, h = Math.round(w * 9 / 16);
      renderer.setSize(w, h, false); camera.aspect = w / h; camera.updateProjectionMatrix(); render(); }
    controls.addEventListener('change', render);
    window.addEventListener('resize', resize);
    function toggle(id, fn){ var el = document.getElementById(id);
      el.addEventListener('change', function(){ fn(el.checked); render(); }); }
    toggle('show-mesh', function(on){ if (mesh) mesh.visible = on; });
    toggle('show-cams', function(on){ if (cams) cams.visible = on; });
    toggle('show-shading', function(on){ if (mesh) mesh.material = on ? shaded : flat; });
    resize();
    status.textContent = 'three.js r' + THREE.REVISION;
    canvas.setAttribute('data-ready', '1');
  }).catch(function(e){ status.textContent = '3D view failed: ' + e; });
})();
"""


def _asset(name: str) -> str:
    text = (ASSETS / name).read_text()
    if "</script" in text.lower():
        raise RuntimeError(f"{name}: contains </script and cannot be inlined")
    return text


__all__ = ["ASSETS", "THREE_VERSION"]

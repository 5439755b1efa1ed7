/* shapesil report: the interactive 3D view (a classic script; needs three.min.js first).
 * Reads the scene stages/report_view3d.py inlined as JSON (world frame, the run's units)
 * and builds, in every <div class="view3d" data-scene="ID">, a canvas with orbit, pan,
 * zoom and reset, layer switches, and the list of grasps (picking one highlights it).
 * Renders on demand (after each change), not in a loop. When everything is drawn the
 * panel's data-ready attribute is "1" (tests wait for it). */
(function () {
  'use strict';
  var T = window.THREE;

  var CSS = [
    '.view3d{display:flex;gap:10px;align-items:stretch;max-width:100%;margin:.4em 0}',
    '.view3d .v3-canvas{position:relative;flex:1 1 auto;min-width:0;height:560px;border:1px solid #ccc;background:#f7f7f5}',
    '.view3d canvas{display:block;width:100%;height:100%;outline:none}',
    '.view3d .v3-side{flex:0 0 230px;font-size:.85em}',
    '.view3d .v3-side h3{font-size:1em;margin:.2em 0 .3em}',
    '.view3d .v3-side label{display:block;margin:.15em 0;cursor:pointer}',
    '.view3d .v3-sw{display:inline-block;width:.8em;height:.8em;margin:0 .35em 0 .1em;border:1px solid #777;vertical-align:-.05em}',
    '.view3d button{font:inherit;margin:.2em .3em .2em 0;padding:.15em .6em;cursor:pointer}',
    '.view3d ol.v3-grasps{list-style:none;padding:0;margin:.2em 0}',
    '.view3d ol.v3-grasps li{padding:.2em .4em;margin:.1em 0;border:1px solid #ddd;border-radius:3px;cursor:pointer}',
    '.view3d ol.v3-grasps li.picked{background:#fff3c4;border-color:#e0b000;font-weight:bold}',
    '.view3d .v3-legend{position:absolute;left:8px;bottom:6px;font-size:12px;color:#333;background:rgba(255,255,255,.8);padding:2px 6px;border-radius:3px;pointer-events:none}',
    '.view3d .v3-msg{padding:1em;color:#b00020}'
  ].join('\n');

  function bytes(b64) {
    var s = atob(b64), a = new Uint8Array(s.length);
    for (var i = 0; i < s.length; i++) a[i] = s.charCodeAt(i);
    return a;
  }
  function points(q) {  // {lo, step, n, data}: 16-bit little-endian integers -> Float32Array (3n)
    var b = bytes(q.data), dv = new DataView(b.buffer), out = new Float32Array(3 * q.n);
    for (var i = 0; i < 3 * q.n; i++) out[i] = q.lo[i % 3] + q.step[i % 3] * dv.getUint16(2 * i, true);
    return out;
  }
  function faces(f) {
    var b = bytes(f.data), dv = new DataView(b.buffer), n = 3 * f.n;
    var out = f.bits === 16 ? new Uint16Array(n) : new Uint32Array(n);
    for (var i = 0; i < n; i++) out[i] = f.bits === 16 ? dv.getUint16(2 * i, true) : dv.getUint32(4 * i, true);
    return out;
  }
  function v3(p) { return new T.Vector3(p[0], p[1], p[2]); }
  function el(tag, attrs, text) {
    var e = document.createElement(tag);
    for (var k in attrs || {}) e.setAttribute(k, attrs[k]);
    if (text !== undefined) e.textContent = text;
    return e;
  }

  function meshGeometry(m) {
    var g = new T.BufferGeometry();
    g.setAttribute('position', new T.BufferAttribute(points(m.V), 3));
    g.setIndex(new T.BufferAttribute(faces(m.F), 1));
    g.computeVertexNormals();
    return g;
  }
  function lineGeometry(pts) {  // pts: array of [x, y, z]
    var g = new T.BufferGeometry();
    g.setAttribute('position', new T.Float32BufferAttribute([].concat.apply([], pts), 3));
    return g;
  }
  function tube(a, b, radius, material) {  // a cylinder from a to b
    var A = v3(a), B = v3(b), d = B.clone().sub(A), len = d.length();
    var m = new T.Mesh(new T.CylinderGeometry(radius, radius, len, 10, 1), material);
    m.position.copy(A).addScaledVector(d, 0.5);
    m.quaternion.setFromUnitVectors(new T.Vector3(0, 1, 0), d.normalize());
    return m;
  }
  function cone(tipAt, dir, radius, height, material) {
    var D = v3(dir).normalize();
    var m = new T.Mesh(new T.ConeGeometry(radius, height, 14), material);
    m.position.copy(v3(tipAt)).addScaledVector(D, -height / 2);
    m.quaternion.setFromUnitVectors(new T.Vector3(0, 1, 0), D);
    return m;
  }
  function label(text, colour, size) {  // a text sprite, ``size`` of the view's height tall whatever the zoom
    var c = document.createElement('canvas'), ctx = c.getContext('2d'), px = 48;
    ctx.font = 'bold ' + px + 'px sans-serif';
    var w = Math.ceil(ctx.measureText(text).width) + 16;
    c.width = w; c.height = px + 16;
    ctx.font = 'bold ' + px + 'px sans-serif';
    ctx.fillStyle = 'rgba(255,255,255,0.75)'; ctx.fillRect(0, 0, c.width, c.height);
    ctx.fillStyle = colour; ctx.textBaseline = 'middle'; ctx.fillText(text, 8, c.height / 2);
    var tex = new T.CanvasTexture(c); tex.colorSpace = T.SRGBColorSpace;
    var s = new T.Sprite(new T.SpriteMaterial({ map: tex, depthTest: false, transparent: true, sizeAttenuation: false }));
    s.scale.set(size * c.width / c.height, size, 1);
    s.renderOrder = 10;
    return s;
  }
  var BOX_FACES = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]];
  var BOX_EDGES = [[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]];

  function build(panel, S) {
    var R = S.radius, units = S.units;
    var frame = el('div', { 'class': 'v3-canvas' }), side = el('div', { 'class': 'v3-side' });
    panel.appendChild(frame); panel.appendChild(side);
    var renderer;
    try {
      renderer = new T.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    } catch (e) {
      frame.appendChild(el('div', { 'class': 'v3-msg' }, 'This browser cannot draw WebGL, which the 3D view needs.'));
      panel.setAttribute('data-ready', 'no-webgl');
      return;
    }
    renderer.setPixelRatio(window.devicePixelRatio || 1);
    renderer.setClearColor(0xf7f7f5, 1);
    frame.appendChild(renderer.domElement);
    var scene = new T.Scene();
    var up = v3(S.ground.known ? S.ground.normal : [0, 0, 1]);
    var camera = new T.PerspectiveCamera(40, 1, R / 100, R * 400);
    camera.up.copy(up);
    scene.add(new T.HemisphereLight(0xffffff, 0x666666, 1.6));
    var sun = new T.DirectionalLight(0xffffff, 1.6);
    camera.add(sun); sun.position.set(0.3, 0.6, 1); scene.add(camera);

    var layers = [];  // {key, name, colour, group}
    function layer(key, name, colour, on) {
      var g = new T.Group(); g.name = key; g.visible = on !== false; scene.add(g);
      layers.push({ key: key, name: name, colour: colour, group: g });
      return g;
    }
    var centre = v3(S.centre);

    // the carved cloud
    if (S.cloud) {
      var cg = layer('cloud', 'carved cloud (' + S.cloud.n + (S.cloud.total > S.cloud.n ? ' of ' + S.cloud.total : '') + ' points)', '#35506b');
      var pg = new T.BufferGeometry();
      pg.setAttribute('position', new T.BufferAttribute(points(S.cloud), 3));
      cg.add(new T.Points(pg, new T.PointsMaterial({ color: 0x35506b, size: R * 0.012, sizeAttenuation: true })));
    }
    // the superquadric, a colour per part
    var sqg = layer('superquadric', S.parts.length > 1 ? 'superquadric (' + S.parts.length + ' parts)' : 'superquadric', S.parts[0].colour);
    S.parts.forEach(function (p) {
      var m = new T.Mesh(meshGeometry(p), new T.MeshStandardMaterial({
        color: p.colour, roughness: 0.55, metalness: 0.0, transparent: true, opacity: 0.55, depthWrite: false }));
      m.renderOrder = 2; sqg.add(m);
    });
    // the truth
    if (S.truth) {
      var tg = layer('truth', S.truth.label, S.truth.colour);
      tg.add(new T.Mesh(meshGeometry(S.truth), new T.MeshBasicMaterial({ color: S.truth.colour, wireframe: true, transparent: true, opacity: 0.6 })));
    }
    // the cameras: frustum, image on the image plane, silhouette outline
    var pending = 0, built = false;
    function loaded() { pending -= 1; if (built && pending === 0) ready(); render(); }
    if (S.cameras.length) {
      var camg = layer('cameras', 'cameras (' + S.cameras.length + ')', '#444444');
      var imgg = layer('images', 'camera images', '#bbbbbb');
      var silg = layer('silhouettes', 'silhouette outlines', S.silhouette_colour);
      var frustumMat = new T.LineBasicMaterial({ color: 0x444444 });
      var rayMat = new T.LineDashedMaterial({ color: 0x888888, dashSize: R * 0.06, gapSize: R * 0.04 });
      var silMat = new T.LineBasicMaterial({ color: S.silhouette_colour, depthTest: false });
      var loader = new T.TextureLoader();
      S.cameras.forEach(function (c) {
        var k = c.corners, segs = [];
        for (var i = 0; i < 4; i++) { segs.push(c.centre, k[i], k[i], k[(i + 1) % 4]); }
        camg.add(new T.LineSegments(lineGeometry(segs), frustumMat));
        var ray = new T.Line(lineGeometry([c.centre, c.target]), rayMat);
        ray.computeLineDistances(); camg.add(ray);
        var lab = label(c.name, '#222', 0.024);
        lab.center.set(0.5, -0.3); lab.position.copy(v3(c.centre)); camg.add(lab);
        if (c.image) {
          var g = new T.BufferGeometry();
          g.setAttribute('position', new T.Float32BufferAttribute([].concat(k[0], k[1], k[2], k[3]), 3));
          g.setAttribute('uv', new T.Float32BufferAttribute([0, 1, 1, 1, 1, 0, 0, 0], 2));
          g.setIndex([0, 3, 1, 1, 3, 2]);
          var mat = new T.MeshBasicMaterial({ side: T.DoubleSide, color: 0xffffff });
          pending += 1;
          loader.load(c.image, function (tex) { tex.colorSpace = T.SRGBColorSpace; mat.map = tex; mat.needsUpdate = true; loaded(); },
                      undefined, function () { loaded(); });
          imgg.add(new T.Mesh(g, mat));
        }
        c.outline.forEach(function (loop) {
          var l = new T.LineLoop(lineGeometry(loop), silMat); l.renderOrder = 5; silg.add(l);
        });
      });
    }
    // the ground: support plane and grid; the axes
    var G = S.ground, u = v3(G.u), v = v3(G.v), n = v3(G.normal), gc = v3(G.centre);
    if (G.known) {
      var spg = layer('plane', 'support plane', '#c9c4b5');
      var pl = new T.BufferGeometry(), h = G.half, q = [];
      [[-1, -1], [1, -1], [1, 1], [-1, 1]].forEach(function (s) {
        var p = gc.clone().addScaledVector(u, s[0] * h).addScaledVector(v, s[1] * h); q.push(p.x, p.y, p.z);
      });
      pl.setAttribute('position', new T.Float32BufferAttribute(q, 3)); pl.setIndex([0, 1, 2, 0, 2, 3]);
      spg.add(new T.Mesh(pl, new T.MeshBasicMaterial({ color: 0xc9c4b5, side: T.DoubleSide, transparent: true, opacity: 0.45, depthWrite: false })));
    }
    var gridg = layer('grid', 'grid, ' + G.step_label + ' squares' + (G.known ? '' : ' (no support plane known: under the object)'), '#999999');
    var grid = new T.GridHelper(2 * G.half, Math.round(2 * G.half / G.step), 0x8a8a8a, 0xb5b5b5);
    // GridHelper lies in its x-z plane, normal +y: turn it onto (u, n, v)
    var basis = new T.Quaternion().setFromUnitVectors(new T.Vector3(0, 1, 0), n);
    grid.quaternion.copy(basis);
    var ux = new T.Vector3(1, 0, 0).applyQuaternion(basis);
    grid.quaternion.premultiply(new T.Quaternion().setFromUnitVectors(ux, u));
    grid.position.copy(gc).addScaledVector(n, R * 0.002);
    gridg.add(grid);
    var A = S.axes, axg = layer('axes', 'world axes x y z, ' + A.label + ' long', '#d62728');
    [[1, 0, 0, '#d62728', 'x'], [0, 1, 0, '#2ca02c', 'y'], [0, 0, 1, '#1f5fd6', 'z']].forEach(function (a) {
      var mat = new T.MeshBasicMaterial({ color: a[3] }), o = A.origin, L = A.length;
      var end = [o[0] + a[0] * L, o[1] + a[1] * L, o[2] + a[2] * L];
      axg.add(tube(o, end, L * 0.035, mat));
      axg.add(cone(end, [a[0], a[1], a[2]], L * 0.09, L * 0.22, mat));
      var lab = label(a[4], a[3], 0.026);
      lab.position.set(o[0] + a[0] * L * 1.35, o[1] + a[1] * L * 1.35, o[2] + a[2] * L * 1.35); axg.add(lab);
    });
    var alab = label(A.label, '#333', 0.022);
    alab.position.copy(v3(A.origin)).addScaledVector(u, A.length * 0.5).addScaledVector(v, -A.length * 0.25); axg.add(alab);

    // the grasps
    var graspObjs = [];
    if (S.grasps.length) {
      var gg = layer('grasps', 'grasps (top ' + S.grasps.length + ')', S.grasps[0].colour);
      S.grasps.forEach(function (gr) {
        var grp = new T.Group(), solid = new T.MeshStandardMaterial({ color: gr.colour, roughness: 0.5, side: T.DoubleSide, transparent: true, opacity: 1 });
        var edge = new T.LineBasicMaterial({ color: 0x222222, transparent: true, opacity: 1 });
        var palm = new T.MeshStandardMaterial({ color: gr.colour, roughness: 0.5, side: T.DoubleSide, transparent: true, opacity: 0.18, depthWrite: false });
        var w = Math.max(gr.width, R * 0.05), r = Math.max(R * 0.008, w * 0.02);
        gr.fingers.forEach(function (box) {
          var g = new T.BufferGeometry(), idx = [];
          g.setAttribute('position', new T.Float32BufferAttribute([].concat.apply([], box), 3));
          BOX_FACES.forEach(function (f) { idx.push(f[0], f[1], f[2], f[0], f[2], f[3]); });
          g.setIndex(idx); g.computeVertexNormals();
          grp.add(new T.Mesh(g, solid));
          var e = []; BOX_EDGES.forEach(function (ij) { e.push(box[ij[0]], box[ij[1]]); });
          grp.add(new T.LineSegments(lineGeometry(e), edge));
        });
        var pg = new T.BufferGeometry();
        pg.setAttribute('position', new T.Float32BufferAttribute([].concat.apply([], gr.palm), 3));
        pg.setIndex([0, 1, 2, 0, 2, 3]); pg.computeVertexNormals();
        grp.add(new T.Mesh(pg, palm));  // see-through: a palm is wider than most objects
        grp.add(new T.LineLoop(lineGeometry(gr.palm), edge));
        grp.add(tube(gr.closing[0], gr.closing[1], r, solid));
        gr.contacts.forEach(function (c) {
          var s = new T.Mesh(new T.SphereGeometry(r * 2.2, 14, 10), solid); s.position.copy(v3(c)); grp.add(s);
        });
        var ap = gr.approach, dir = v3(ap[1]).sub(v3(ap[0]));
        grp.add(tube(ap[0], ap[1], r * 0.7, solid));
        grp.add(cone(ap[1], [dir.x, dir.y, dir.z], r * 2.5, r * 7, solid));
        gg.add(grp);
        graspObjs.push({ group: grp, solid: solid, edge: edge, palm: palm, data: gr });
      });
    }

    // the side bar: layers, view buttons, grasps
    side.appendChild(el('h3', {}, 'Layers'));
    layers.forEach(function (L) {
      var lab = el('label'), box = el('input', { type: 'checkbox', 'data-layer': L.key });
      box.checked = L.group.visible;
      box.addEventListener('change', function () { L.group.visible = box.checked; render(); });
      var sw = el('span', { 'class': 'v3-sw' }); sw.style.background = L.colour;
      lab.appendChild(box); lab.appendChild(sw); lab.appendChild(document.createTextNode(L.name));
      side.appendChild(lab);
    });
    side.appendChild(el('h3', {}, 'View'));
    var bReset = el('button', { type: 'button', 'data-action': 'reset' }, 'reset'),
        bObject = el('button', { type: 'button', 'data-action': 'object' }, 'object');
    side.appendChild(bReset); side.appendChild(bObject);
    var picked = -1, info = null;
    if (graspObjs.length) {
      side.appendChild(el('h3', {}, 'Grasps (best first)'));
      var list = el('ol', { 'class': 'v3-grasps' });
      info = el('div', { 'class': 'muted' });
      graspObjs.forEach(function (o, k) {
        var li = el('li', { 'data-grasp': String(k), 'aria-pressed': 'false', tabindex: '0' });
        var sw = el('span', { 'class': 'v3-sw' }); sw.style.background = o.data.colour;
        li.appendChild(sw);
        li.appendChild(document.createTextNode('grasp ' + o.data.rank + ': q ' + o.data.quality.toFixed(2)));
        li.addEventListener('click', function () { pick(picked === k ? -1 : k); });
        li.addEventListener('keydown', function (ev) { if (ev.key === 'Enter' || ev.key === ' ') { ev.preventDefault(); pick(picked === k ? -1 : k); } });
        list.appendChild(li); o.li = li;
      });
      side.appendChild(list); side.appendChild(info);
    }
    function pick(k) {  // highlight grasp k (the others fade), -1: all as drawn
      picked = k;
      graspObjs.forEach(function (o, i) {
        var on = k < 0 || i === k;
        o.solid.opacity = on ? 1 : 0.12; o.edge.opacity = on ? 1 : 0.12; o.palm.opacity = on ? 0.18 : 0.04;
        o.solid.emissive = new T.Color(i === k ? 0x555555 : 0x000000);
        o.solid.depthWrite = on; o.group.renderOrder = i === k ? 4 : 0;
        o.li.classList.toggle('picked', i === k); o.li.setAttribute('aria-pressed', String(i === k));
      });
      if (info) {
        var d = k >= 0 ? graspObjs[k].data : null;
        info.textContent = d ? 'grasp ' + d.rank + ' (' + d.kind + '): quality ' + d.quality.toFixed(3) + ', width ' + (d.width).toPrecision(3) + ' ' + units : '';
      }
      render();
    }
    var legend = el('div', { 'class': 'v3-legend' },
      'world frame, units ' + units + ' \u00b7 grid ' + G.step_label + ' \u00b7 axes x red, y green, z blue, ' + A.label +
      ' \u00b7 origin of the axes at (' + A.origin.map(function (c) { return c.toFixed(3); }).join(', ') + ') ' + units);
    frame.appendChild(legend);

    // camera placement: reset frames the object and every camera; "object" the object alone
    var controls = new T.OrbitControls(camera, renderer.domElement);
    controls.enableDamping = false; controls.screenSpacePanning = true;
    function framePoints(c, pts, dirFrom, margin) {  // look at c from dirFrom, as close as keeps every point in view
      var back = dirFrom.clone().normalize(), right = new T.Vector3().crossVectors(up, back);
      if (right.length() < 1e-9) right.set(1, 0, 0).addScaledVector(back, -back.x);
      right.normalize();
      var upv = new T.Vector3().crossVectors(back, right);
      var tv = Math.tan(camera.fov * Math.PI / 360) / margin, th = tv * camera.aspect, d = 0;
      pts.forEach(function (p) {
        var o = p.clone().sub(c), z = o.dot(back);
        d = Math.max(d, z + Math.abs(o.dot(right)) / th, z + Math.abs(o.dot(upv)) / tv);
      });
      camera.position.copy(c).addScaledVector(back, Math.max(d, R * 0.5));
      controls.target.copy(c); camera.lookAt(c); controls.update();
    }
    function boxCorners(c, r) {
      var out = [];
      [-1, 1].forEach(function (a) { [-1, 1].forEach(function (b) { [-1, 1].forEach(function (e) {
        out.push(new T.Vector3(c.x + a * r, c.y + b * r, c.z + e * r)); }); }); });
      return out;
    }
    function homeDirection() {
      // cameras on one side: from their side, turned a little so none looks straight on; cameras all
      // around: from the middle of the widest gap between them, so none stands between you and the object
      var az = [], m = new T.Vector3();
      S.cameras.forEach(function (c) {
        var d = v3(c.centre).sub(centre); d.addScaledVector(up, -d.dot(up));
        if (d.length() < 1e-9 * R) return;
        d.normalize(); m.add(d); az.push(Math.atan2(d.dot(v), d.dot(u)));
      });
      var a = 0.6;
      if (az.length && m.length() > 0.5 * az.length) {
        a = Math.atan2(m.dot(v), m.dot(u)) + 0.35;
      } else if (az.length) {
        az.sort(function (x, y) { return x - y; });
        var best = -1;
        for (var i = 0; i < az.length; i++) {
          var next = i + 1 < az.length ? az[i + 1] : az[0] + 2 * Math.PI, gap = next - az[i];
          if (gap > best) { best = gap; a = az[i] + gap / 2; }
        }
      }
      var d = u.clone().multiplyScalar(Math.cos(a)).addScaledVector(v, Math.sin(a));
      return d.multiplyScalar(Math.cos(0.7)).addScaledVector(up, Math.sin(0.7)).normalize();
    }
    function home() {
      var pts = boxCorners(centre, R);
      S.cameras.forEach(function (c) { pts.push(v3(c.centre)); c.corners.forEach(function (k) { pts.push(v3(k)); }); });
      framePoints(centre, pts, homeDirection(), 1.15);
      render();
    }
    bReset.addEventListener('click', home);
    bObject.addEventListener('click', function () {
      framePoints(centre, boxCorners(centre, R), camera.position.clone().sub(controls.target), 1.3); render();
    });
    renderer.domElement.addEventListener('dblclick', home);

    var queued = false;
    function render() {
      if (queued) return;
      queued = true;
      requestAnimationFrame(function () { queued = false; renderer.render(scene, camera); });
    }
    controls.addEventListener('change', render);
    function resize() {
      var w = frame.clientWidth, h = frame.clientHeight;
      if (!w || !h) return;
      renderer.setSize(w, h, false); camera.aspect = w / h; camera.updateProjectionMatrix(); render();
    }
    new ResizeObserver(resize).observe(frame);
    resize(); home();
    function ready() {
      requestAnimationFrame(function () { renderer.render(scene, camera); panel.setAttribute('data-ready', '1'); });
    }
    built = true;
    if (pending === 0) ready();
  }

  function start() {
    var style = document.createElement('style'); style.textContent = CSS; document.head.appendChild(style);
    document.querySelectorAll('div.view3d[data-scene]').forEach(function (panel) {
      var src = document.getElementById(panel.getAttribute('data-scene'));
      if (!T || !src) { panel.textContent = 'The 3D view could not start: its script or data is missing.'; return; }
      build(panel, JSON.parse(src.textContent));
    });
  }
  if (document.readyState === 'loading') document.addEventListener('DOMContentLoaded', start); else start();
})();

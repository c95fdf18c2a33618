// The 3D view of an OctoMap: occupied leaves as instanced boxes of their own size,
// coloured by height (or by their own colour for ColorOcTree maps), an optional faint
// free layer, and the slabs of heights a 2D map was cut from. The boxes come from
// GET /api/maps/{id}/voxels (format: kb/mapping/voxels.py); a coarse cut is drawn first
// and a finer one is fetched when the camera comes close.
import * as THREE from "three";
import { OrbitControls } from "./vendor/three/OrbitControls.js";

const COARSE_BOXES = 30000;   // first frame: fast even in a software renderer
const FINE_BOXES = 400000;    // when the camera is close
const BACKGROUND = 0xf4f6f8;
const SLAB_COLOURS = { localization: 0xc026d3, navigation: 0xe8710a };

function parseVoxels(buffer) {
  const view = new DataView(buffer);
  const magic = String.fromCharCode(...new Uint8Array(buffer, 0, 4));
  if (magic !== "RVX1") throw new Error("not a voxel answer");
  const occupied = view.getUint32(4, true);
  const free = view.getUint32(8, true);
  const header = {
    occupied, free, depth: view.getUint32(12, true), flags: view.getUint32(16, true),
    resolution: view.getFloat32(20, true),
    low: [0, 1, 2].map((i) => view.getFloat32(24 + 4 * i, true)),
    high: [0, 1, 2].map((i) => view.getFloat32(36 + 4 * i, true)),
  };
  header.boxes = new Float32Array(buffer, 48, 4 * (occupied + free));
  header.colours = header.flags & 1 ? new Uint8Array(buffer, 48 + 16 * (occupied + free), 3 * occupied) : null;
  return header;
}

function heightColour(t, colour) {
  // Low is blue, high is red, through green and yellow (octovis' height map).
  colour.setHSL((1 - Math.min(Math.max(t, 0), 1)) * 0.7, 0.75, 0.5);
  return colour;
}

function boxMesh(voxels, first, count, material, colourBy) {
  const mesh = new THREE.InstancedMesh(new THREE.BoxGeometry(1, 1, 1), material, Math.max(count, 1));
  mesh.count = count;
  const matrix = new THREE.Matrix4();
  const colour = new THREE.Color();
  const span = Math.max(voxels.high[2] - voxels.low[2], 1e-6);
  for (let i = 0; i < count; i++) {
    const b = 4 * (first + i);
    const edge = voxels.boxes[b + 3];
    matrix.makeScale(edge, edge, edge);
    matrix.setPosition(voxels.boxes[b], voxels.boxes[b + 1], voxels.boxes[b + 2]);
    mesh.setMatrixAt(i, matrix);
    if (colourBy === "own") {
      const c = voxels.colours;
      colour.setRGB(c[3 * i] / 255, c[3 * i + 1] / 255, c[3 * i + 2] / 255, THREE.SRGBColorSpace);
      mesh.setColorAt(i, colour);
    } else if (colourBy === "height") {
      mesh.setColorAt(i, heightColour((voxels.boxes[b + 2] - voxels.low[2]) / span, colour));
    }
  }
  mesh.instanceMatrix.needsUpdate = true;
  if (mesh.instanceColor) mesh.instanceColor.needsUpdate = true;
  mesh.frustumCulled = false;
  return mesh;
}

function hasWebGL(canvas) {
  try {
    return Boolean(canvas.getContext("webgl2") || canvas.getContext("webgl"));
  } catch (error) {
    return false;
  }
}

async function fetchVoxels(url, boxes, free) {
  const response = await fetch(`${url}?max_boxes=${boxes}${free ? "&free=1" : ""}`);
  if (!response.ok) throw new Error(`${response.status} ${await response.text()}`);
  return parseVoxels(await response.arrayBuffer());
}

async function start(root) {
  const status = root.querySelector(".view3d-status");
  const canvas = root.querySelector("canvas");
  const hook = (window.roboearthView = { ready: false, slabs: [], boxes: 0, depth: null, firstFrameMs: null });
  if (!hasWebGL(canvas)) {
    canvas.remove();
    status.textContent = "This browser offers no WebGL, so the 3D view cannot be drawn here. "
      + "The 2D maps and downloads above do not need it.";
    hook.ready = true;
    hook.webgl = false;
    return;
  }
  hook.webgl = true;
  const url = root.dataset.voxels;
  const slabs = JSON.parse(root.dataset.slabs || "[]");
  const renderer = new THREE.WebGLRenderer({ canvas, antialias: false });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setClearColor(BACKGROUND);
  const scene = new THREE.Scene();
  scene.add(new THREE.HemisphereLight(0xffffff, 0x667788, 2.2));
  const sun = new THREE.DirectionalLight(0xffffff, 1.2);
  sun.position.set(1, 0.6, 2);
  scene.add(sun);
  const camera = new THREE.PerspectiveCamera(50, 1, 0.01, 1e5);
  camera.up.set(0, 0, 1);
  const controls = new OrbitControls(camera, canvas);
  controls.screenSpacePanning = true;

  // The page's inline script has asked for the coarse cut already (same URL and budget).
  const voxels = window.roboearthFirstVoxels
    ? parseVoxels(await window.roboearthFirstVoxels)
    : await fetchVoxels(url, COARSE_BOXES, false);
  const centre = voxels.low.map((v, i) => (v + voxels.high[i]) / 2);
  const radius = Math.max(0.5, Math.hypot(...voxels.high.map((v, i) => v - voxels.low[i])) / 2);
  camera.position.set(centre[0] - radius * 1.1, centre[1] - radius * 1.3, centre[2] + radius * 1.0);
  camera.near = radius / 1000;
  camera.far = radius * 20;
  controls.target.set(...centre);
  controls.update();

  const solid = new THREE.MeshLambertMaterial({ color: 0xffffff });
  let occupied = boxMesh(voxels, 0, voxels.occupied, solid, voxels.colours ? "own" : "height");
  scene.add(occupied);
  let level = { boxes: COARSE_BOXES, depth: voxels.depth, count: voxels.occupied };

  for (const slab of slabs) {
    const thickness = Math.max(slab.max_z - slab.min_z, 1e-3);
    const mesh = new THREE.Mesh(
      new THREE.BoxGeometry(voxels.high[0] - voxels.low[0] + 0.4, voxels.high[1] - voxels.low[1] + 0.4, thickness),
      new THREE.MeshBasicMaterial({ color: SLAB_COLOURS[slab.kind] || 0x888888, transparent: true,
                                     opacity: 0.35, depthWrite: false }));
    mesh.position.set(centre[0], centre[1], (slab.min_z + slab.max_z) / 2);
    mesh.name = `slab-${slab.kind}`;
    scene.add(mesh);
    hook.slabs.push({ kind: slab.kind, minZ: mesh.position.z - thickness / 2,
                      maxZ: mesh.position.z + thickness / 2, robots: slab.robots || [] });
  }

  let freeLayer = null;
  const freeToggle = root.querySelector(".view3d-free");
  const describe = () => {
    const finer = level.depth < 16 && level.boxes < FINE_BOXES ? "; zoom in for finer detail" : "";
    status.textContent = `${level.count.toLocaleString()} occupied boxes, tree cut at depth ${level.depth} of 16`
      + `${finer}. Drag to orbit, right-drag to pan, scroll to zoom.`;
  };

  const resize = () => {
    const width = canvas.clientWidth || 800;
    const height = canvas.clientHeight || 480;
    renderer.setSize(width, height, false);
    camera.aspect = width / height;
    camera.updateProjectionMatrix();
  };
  let pending = false;
  const render = () => {
    if (pending) return;
    pending = true;
    requestAnimationFrame(() => {
      pending = false;
      resize();
      renderer.render(scene, camera);
    });
  };

  let refining = false;
  controls.addEventListener("change", () => {
    render();
    const close = camera.position.distanceTo(controls.target) < radius * 0.6;
    if (close && !refining && level.boxes < FINE_BOXES && level.depth < 16) {
      refining = true;
      fetchVoxels(url, FINE_BOXES, false).then((fine) => {
        scene.remove(occupied);
        occupied.geometry.dispose();
        occupied = boxMesh(fine, 0, fine.occupied, solid, fine.colours ? "own" : "height");
        scene.add(occupied);
        level = { boxes: FINE_BOXES, depth: fine.depth, count: fine.occupied };
        hook.boxes = fine.occupied;
        hook.depth = fine.depth;
        describe();
        render();
      }).catch((error) => { status.textContent = `Could not load finer boxes: ${error.message}`; });
    }
  });
  freeToggle?.addEventListener("change", async () => {
    if (freeToggle.checked && !freeLayer) {
      const withFree = await fetchVoxels(url, level.boxes, true);
      freeLayer = boxMesh(withFree, withFree.occupied, withFree.free,
        new THREE.MeshBasicMaterial({ color: 0x2da44e, transparent: true, opacity: 0.05, depthWrite: false }),
        "none");
      scene.add(freeLayer);
    }
    if (freeLayer) freeLayer.visible = freeToggle.checked;
    render();
  });
  window.addEventListener("resize", render);

  resize();
  renderer.render(scene, camera);
  requestAnimationFrame(() => {
    hook.firstFrameMs = performance.now();
    hook.boxes = level.count;
    hook.depth = level.depth;
    hook.camera = camera;
    hook.controls = controls;
    hook.scene = scene;
    hook.ready = true;
    root.dataset.ready = "1";
  });
  describe();
}

const root = document.querySelector(".view3d");
if (root) {
  start(root).catch((error) => {
    root.querySelector(".view3d-status").textContent = `The 3D view could not be drawn: ${error.message}`;
    window.roboearthView = { ready: true, error: String(error) };
  });
}

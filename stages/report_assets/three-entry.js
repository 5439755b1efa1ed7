// The entry of three.min.js, the classic-script bundle of three.js the 3D panel loads
// (`make three-assets` rebuilds it with esbuild from the npm packages pinned in the Makefile).
// A classic script, not an ES module: Chromium refuses module scripts from file:// pages.
// Only what stages/report_assets/view3d.js uses is exported (esbuild drops the rest).
import {
  AmbientLight, BufferAttribute, BufferGeometry, CanvasTexture, Color, ConeGeometry, CylinderGeometry,
  DirectionalLight, DoubleSide, Float32BufferAttribute, GridHelper, Group, HemisphereLight, Line,
  LineBasicMaterial, LineDashedMaterial, LineLoop, LineSegments, Mesh, MeshBasicMaterial, MeshStandardMaterial,
  PerspectiveCamera, Points, PointsMaterial, Quaternion, SRGBColorSpace, Scene, SphereGeometry, Sprite,
  SpriteMaterial, TextureLoader, Vector3, WebGLRenderer, REVISION,
} from 'three';
import { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';

window.THREE = {
  AmbientLight, BufferAttribute, BufferGeometry, CanvasTexture, Color, ConeGeometry, CylinderGeometry,
  DirectionalLight, DoubleSide, Float32BufferAttribute, GridHelper, Group, HemisphereLight, Line,
  LineBasicMaterial, LineDashedMaterial, LineLoop, LineSegments, Mesh, MeshBasicMaterial, MeshStandardMaterial,
  PerspectiveCamera, Points, PointsMaterial, Quaternion, SRGBColorSpace, Scene, SphereGeometry, Sprite,
  SpriteMaterial, TextureLoader, Vector3, WebGLRenderer, REVISION, OrbitControls,
};

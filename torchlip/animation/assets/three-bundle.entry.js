// Entry of the vendored three.js bundle used by the viewer page (three-bundle.min.js):
//   npm install three@0.187.0 esbuild
//   npx esbuild three-bundle.entry.js --bundle --minify --format=iife --target=es2020 \
//       --outfile=three-bundle.min.js --banner:js="/* three.js 0.187.0 and its GLTFLoader, MIT licence (three.LICENSE) */"
import {
  AmbientLight, AnimationMixer, Box3, Color, DirectionalLight, HemisphereLight, LoopRepeat,
  PerspectiveCamera, Scene, SRGBColorSpace, Vector3, WebGLRenderer,
} from 'three';
import { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';

window.TorchlipThree = {
  AmbientLight, AnimationMixer, Box3, Color, DirectionalLight, HemisphereLight, LoopRepeat,
  PerspectiveCamera, Scene, SRGBColorSpace, Vector3, WebGLRenderer, GLTFLoader,
};

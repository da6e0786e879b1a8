// What the official Spine runtime makes of a `neuralpuppet export --format spine` folder.
//
//   node tests/js/spine_world.mjs SPINE_CORE FOLDER [NAME] [TIME ...]
//
// SPINE_CORE is an installed @esotericsoftware/spine-core 4.2.x (the package folder, the one
// holding its package.json). It is never a dependency of this project: its licence binds
// whoever uses it to a Spine licence, so tests/test_engines_spine.py runs this script only
// when the user has installed it themselves (NEURALPUPPET_SPINE_CORE, or node_modules under
// tests/js or NODE_PATH) and skips otherwise.
//
// It loads FOLDER/NAME.atlas (TextureAtlas, with a stand-in texture: nothing is drawn) and
// FOLDER/NAME.json (SkeletonJson + AtlasAttachmentLoader), then for each TIME (default: every
// key time of the animation's timelines) puts the skeleton in its setup pose, applies the
// animation at that time, updates the world transforms and prints, as one JSON object on
// stdout, every slot's world vertices (MeshAttachment.computeWorldVertices, Spine's y-up axes)
// and the draw order:
//
//   {"version": "4.2.x", "animation": "...", "duration": d,
//    "frames": [{"time": t, "drawOrder": [slot names back to front],
//                "slots": {slot: [x0, y0, x1, y1, ...]}}, ...]}
//
// Times are taken to float32 first (Math.fround), as the runtime stores key times: a key at
// 0.1 s is stored as 0.10000000149, and applying at the float64 0.1 would land just before it.

import { readFileSync } from "node:fs";
import { join } from "node:path";
import { pathToFileURL } from "node:url";

const [spineCore, folder, nameArg, ...timeArgs] = process.argv.slice(2);
if (!spineCore || !folder) {
  console.error("usage: node spine_world.mjs SPINE_CORE FOLDER [NAME] [TIME ...]");
  process.exit(2);
}
const pkg = JSON.parse(readFileSync(join(spineCore, "package.json"), "utf8"));
const spine = await import(pathToFileURL(join(spineCore, pkg.main || "dist/index.js")).href);

let name = nameArg;
if (!name || name === "-") {
  const { readdirSync } = await import("node:fs");
  const found = readdirSync(folder).filter((f) => f.endsWith(".json"));
  if (found.length !== 1) throw new Error(`${folder}: expected one .json, found ${found.length}`);
  name = found[0].slice(0, -5);
}

class StandInTexture extends spine.Texture {
  setFilters() {}
  setWraps() {}
  dispose() {}
}

const atlas = new spine.TextureAtlas(readFileSync(join(folder, `${name}.atlas`), "utf8"));
for (const page of atlas.pages) page.setTexture(new StandInTexture({ width: page.width, height: page.height }));
const json = new spine.SkeletonJson(new spine.AtlasAttachmentLoader(atlas));
const data = json.readSkeletonData(readFileSync(join(folder, `${name}.json`), "utf8"));
const skeleton = new spine.Skeleton(data);
const animation = data.animations[0];

let times = timeArgs.map(Number);
if (!times.length && animation) {
  const all = new Set();
  for (const tl of animation.timelines) {
    const stride = tl.getFrameEntries();
    for (let i = 0; i < tl.frames.length; i += stride) all.add(tl.frames[i]);
  }
  times = [...all].sort((a, b) => a - b);
}
if (!times.length) times = [0];

const frames = [];
for (const t of times) {
  const time = Math.fround(t);
  skeleton.setToSetupPose();
  if (animation) animation.apply(skeleton, time, time, false, [], 1, spine.MixBlend.setup, spine.MixDirection.mixIn);
  skeleton.updateWorldTransform(spine.Physics.none);
  const slots = {};
  for (const slot of skeleton.slots) {
    const att = slot.getAttachment();
    if (!(att instanceof spine.MeshAttachment)) continue;
    const world = new Float32Array(att.worldVerticesLength);
    att.computeWorldVertices(slot, 0, att.worldVerticesLength, world, 0, 2);
    slots[slot.data.name] = Array.from(world);
  }
  frames.push({ time: t, drawOrder: skeleton.drawOrder.map((s) => s.data.name), slots });
}
process.stdout.write(JSON.stringify({
  version: pkg.version, animation: animation ? animation.name : null,
  duration: animation ? animation.duration : 0, frames,
}) + "\n");

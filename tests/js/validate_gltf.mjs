// Validate a .glb or .gltf with the Khronos glTF validator and print its report as JSON.
//
//   node tests/js/validate_gltf.mjs FILE
//
// External resources of a .gltf (its .bin buffer and .png image) are read from beside the
// file, so they are validated too. Exit status: 0 when the report was printed (read
// report.issues.numErrors for the verdict), 2 when the validator could not run at all.
import fs from 'node:fs';
import path from 'node:path';
import validator from 'gltf-validator';

const file = process.argv[2];
if (!file) {
  console.error('usage: node validate_gltf.mjs FILE.glb|FILE.gltf');
  process.exit(2);
}
const full = path.resolve(file);
try {
  const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(full)), {
    uri: path.basename(full),
    maxIssues: 0, // every issue
    writeTimestamp: false,
    externalResourceFunction: (uri) => new Promise((resolve, reject) => {
      fs.readFile(path.resolve(path.dirname(full), decodeURIComponent(uri)), (err, data) => {
        if (err) reject(err.toString()); else resolve(new Uint8Array(data));
      });
    }),
  });
  process.stdout.write(JSON.stringify(report, null, 1) + '\n');
} catch (err) {
  console.error(`validator failed on ${full}: ${err}`);
  process.exit(2);
}

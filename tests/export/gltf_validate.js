// Validate one .glb/.gltf with the Khronos glTF-Validator (npm package gltf-validator) and print its
// report as JSON on stdout; used by tests/export/test_export_models.py. Usage: node gltf_validate.js FILE
const fs = require("fs");
const path = require("path");
const validator = require("gltf-validator");

const file = process.argv[2];
const asset = new Uint8Array(fs.readFileSync(file));
validator
  .validateBytes(asset, { uri: path.basename(file), maxIssues: 50 })
  .then((report) => {
    process.stdout.write(JSON.stringify(report));
  })
  .catch((error) => {
    process.stderr.write(String(error) + "\n");
    process.exit(2);
  });

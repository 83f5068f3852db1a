// Validate a .glb with the Khronos glTF validator (npm package gltf-validator): prints the issue counts, exits 1 on errors.
const fs = require("fs");
const validator = require("gltf-validator");
const file = process.argv[2];
validator.validateBytes(new Uint8Array(fs.readFileSync(file))).then(report => {
  const i = report.issues;
  console.log(JSON.stringify({errors: i.numErrors, warnings: i.numWarnings, infos: i.numInfos,
    messages: i.messages.filter(m => m.severity <= 1).slice(0, 10)}));
  process.exit(i.numErrors > 0 ? 1 : 0);
}).catch(e => { console.error(e); process.exit(2); });

// Runs the Khronos glTF validator (npm gltf-validator, installed under server/web) on
// each .glb named on the command line; prints {file: {errors, warnings, infos, messages}}.
import fs from "node:fs";
import { createRequire } from "node:module";
import path from "node:path";
import { fileURLToPath } from "node:url";

const here = path.dirname(fileURLToPath(import.meta.url));
const require = createRequire(path.join(here, "..", "server", "web", "package.json"));
const validator = require("gltf-validator");

const report = {};
for (const file of process.argv.slice(2)) {
  const r = await validator.validateBytes(new Uint8Array(fs.readFileSync(file)));
  report[file] = {
    errors: r.issues.numErrors,
    warnings: r.issues.numWarnings,
    infos: r.issues.numInfos,
    messages: r.issues.messages.filter((m) => m.severity <= 1).map((m) => `${m.code} ${m.message} ${m.pointer}`),
  };
}
console.log(JSON.stringify(report));

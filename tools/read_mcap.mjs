// Reads a gtl MCAP shard with the official TypeScript MCAP reader (the library Foxglove uses):
// an independent check that other tools open our files. Usage (Node.js >= 18):
//   npm install @mcap/core @mcap/nodejs @mcap/support && node tools/read_mcap.mjs SHARD.mcap
import { McapIndexedReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";
import { open } from "node:fs/promises";
const fh = await open(process.argv[2], "r");
const reader = await McapIndexedReader.Initialize({ readable: new FileHandleReadable(fh), decompressHandlers: await loadDecompressHandlers() });
const schemas = [...reader.schemasById.values()].map(s => `${s.name} (${s.encoding})`);
let n = 0, first = null;
for await (const m of reader.readMessages()) { if (!first) first = JSON.parse(new TextDecoder().decode(m.data)); n++; }
console.log(JSON.stringify({schemas, channels: reader.channelsById.size, messages: n, first_joints: first.joints.slice(0, 2)}));
await fh.close();

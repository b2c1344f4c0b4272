// Print an sdvt MCAP log as JSON, read with the TypeScript MCAP libraries Foxglove uses:
// @mcap/core (indexed reader), @mcap/nodejs (file access), @mcap/support (zstd chunks), and
// protobufjs for the protobuf channels, decoded from the FileDescriptorSet the file carries
// (client-py/sdvt_client/mcap_log.py writes them; the camera's foxglove.CompressedImage too).
//
//     node tools/mcap-node/read.mjs FILE.mcap
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";

const [path] = process.argv.slice(2);
if (!path) {
  console.error("usage: node read.mjs FILE.mcap");
  process.exit(2);
}
const handle = await open(path, "r");
try {
  const reader = await McapIndexedReader.Initialize({
    readable: new FileHandleReadable(handle),
    decompressHandlers: await loadDecompressHandlers(),
  });
  const decoders = new Map();
  for (const [id, schema] of reader.schemasById) {
    if (schema.encoding === "protobuf") {
      const root = protobuf.Root.fromDescriptor(descriptor.FileDescriptorSet.decode(schema.data));
      const type = root.lookupType(schema.name);
      // bytes (a camera frame's image) as base64, so that they print as JSON.
      const options = { defaults: true, longs: Number, bytes: String };
      decoders.set(id, (data) => type.toObject(type.decode(data), options));
    } else {
      decoders.set(id, (data) => JSON.parse(new TextDecoder().decode(data)));
    }
  }
  const out = { metadata: {}, topics: {} };
  for await (const record of reader.readMetadata({ name: "sdvt" })) {
    out.metadata = Object.fromEntries(record.metadata);
  }
  for await (const message of reader.readMessages()) {
    const channel = reader.channelsById.get(message.channelId);
    const value = decoders.get(channel.schemaId)(message.data);
    (out.topics[channel.topic] ??= []).push({
      sequence: message.sequence,
      logTime: Number(message.logTime),
      publishTime: Number(message.publishTime),
      value,
    });
  }
  console.log(JSON.stringify(out));
} finally {
  await handle.close();
}

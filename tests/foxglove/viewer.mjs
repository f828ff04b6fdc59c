// How Foxglove's viewer turns an MCAP channel into a message reader: `parseChannel` and, for
// `jsonschema` channels, `parseJsonSchema` (packages/mcap-support in the viewer's source, which is not
// published on npm). This file restates their rules, written for graspbag's tests, on top of the
// packages the viewer itself uses for each encoding: protobufjs, @foxglove/rosmsg,
// @foxglove/rosmsg-serialization and @foxglove/rosmsg2-serialization.
//
// The rules that matter for graspbag's own schemas (the viewer refuses the whole channel otherwise):
// - the root and every nested object must say "type": "object" and have "properties";
// - a field's "type" must be one string of boolean, string, number, integer, object or array:
//   no type arrays, no "null", no "$ref" (a field without "type" is refused);
// - array items must say their type the same way; strings may only carry contentEncoding base64;
// - "oneOf" is accepted only as an enumeration of numeric "const" alternatives.
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";
import { parse as parseMessageDefinition } from "@foxglove/rosmsg";
import { MessageReader as Ros1Reader } from "@foxglove/rosmsg-serialization";
import { MessageReader as Ros2Reader } from "@foxglove/rosmsg2-serialization";

const SCALARS = { boolean: "bool", string: "string", number: "float64", integer: "uint32" };

function fieldPath(keyPath, name) {
  return keyPath.concat(name).join(".");
}

/** The viewer's JSON Schema subset: throws exactly where the viewer would refuse the schema. */
export function parseJsonSchema(schema, typeName, keyPath = [], datatypes = new Map()) {
  if (schema.type !== "object") {
    throw new Error(`Expected "type": "object" for schema ${typeName}, got ${JSON.stringify(schema.type)}`);
  }
  if (schema.properties == undefined || typeof schema.properties !== "object") {
    throw new Error(`Schema ${typeName} has no "properties" object`);
  }
  const fields = [];
  for (const [name, field] of Object.entries(schema.properties)) {
    if (Array.isArray(field.oneOf)) {
      if (!field.oneOf.every((alt) => typeof alt.const === "number")) {
        throw new Error(`Unsupported type for ${fieldPath(keyPath, name)}: oneOf alternatives must have number values`);
      }
      fields.push({ name, type: "uint32" });
      continue;
    }
    if (field.type in SCALARS) {
      if (field.type === "string" && field.contentEncoding != undefined && field.contentEncoding !== "base64") {
        throw new Error(`Unsupported contentEncoding ${JSON.stringify(field.contentEncoding)} in ${fieldPath(keyPath, name)}`);
      }
      fields.push({ name, type: SCALARS[field.type] });
    } else if (field.type === "object") {
      parseJsonSchema(field, `${typeName}.${name}`, keyPath.concat(name), datatypes);
      fields.push({ name, type: `${typeName}.${name}`, isComplex: true });
    } else if (field.type === "array") {
      const item = field.items ?? {};
      if (item.type in SCALARS) {
        if (item.type === "string" && item.contentEncoding != undefined) {
          throw new Error(`Unsupported contentEncoding ${JSON.stringify(item.contentEncoding)} for array item ${fieldPath(keyPath, name)}`);
        }
        fields.push({ name, type: SCALARS[item.type], isArray: true });
      } else if (item.type === "object") {
        parseJsonSchema(item, `${typeName}.${name}`, keyPath.concat(name), datatypes);
        fields.push({ name, type: `${typeName}.${name}`, isComplex: true, isArray: true });
      } else {
        throw new Error(`Unsupported type ${JSON.stringify(item.type)} for array item ${fieldPath(keyPath, name)}`);
      }
    } else {
      throw new Error(`Unsupported type ${JSON.stringify(field.type)} for ${fieldPath(keyPath, name)}`);
    }
  }
  datatypes.set(typeName, { definitions: fields });
  return datatypes;
}

function expectSchemaEncoding(channel, expected) {
  if (channel.schema?.encoding !== expected) {
    const got = channel.schema == undefined ? "no encoding" : `schema encoding '${channel.schema.encoding}'`;
    throw new Error(`Message encoding ${channel.messageEncoding} with ${got} is not supported (expected ${expected})`);
  }
}

/** channel = {topic, messageEncoding, schema: {name, encoding, data}} -> {deserialize(bytes)}. */
export function parseChannel(channel) {
  const text = new TextDecoder();
  switch (channel.messageEncoding) {
    case "json": {
      expectSchemaEncoding(channel, "jsonschema");
      const data = channel.schema.data;
      if (data.length > 0) {
        const schema = JSON.parse(text.decode(data));
        if (typeof schema !== "object") throw new Error(`Invalid schema, expected JSON object, got ${typeof schema}`);
        parseJsonSchema(schema, channel.schema.name);
      }
      return { deserialize: (bytes) => JSON.parse(text.decode(bytes)) };
    }
    case "protobuf": {
      expectSchemaEncoding(channel, "protobuf");
      const root = protobuf.Root.fromDescriptor(descriptor.FileDescriptorSet.decode(channel.schema.data));
      root.resolveAll();
      const type = root.lookupType(channel.schema.name);
      return {
        deserialize: (bytes) =>
          type.toObject(type.decode(new Uint8Array(bytes.buffer, bytes.byteOffset, bytes.byteLength)), {
            defaults: true,
            longs: String,
          }),
      };
    }
    case "ros1": {
      expectSchemaEncoding(channel, "ros1msg");
      const reader = new Ros1Reader(parseMessageDefinition(text.decode(channel.schema.data)));
      return { deserialize: (bytes) => reader.readMessage(bytes) };
    }
    case "cdr": {
      expectSchemaEncoding(channel, "ros2msg");
      const reader = new Ros2Reader(parseMessageDefinition(text.decode(channel.schema.data), { ros2: true }));
      return { deserialize: (bytes) => reader.readMessage(bytes) };
    }
    default:
      throw new Error(`Unsupported encoding ${channel.messageEncoding}`);
  }
}

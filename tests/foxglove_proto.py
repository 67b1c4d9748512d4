"""Reading what foxglove-sdk wrote: a protobuf message decoded with the schema its channel carries (a serialized
FileDescriptorSet, as Foxglove itself decodes it), so the tests check the bytes a viewer gets, not the SDK's own
Python objects."""

from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory


class ProtoDecoder:
    """Message classes built from the schemas seen, by schema name."""

    def __init__(self) -> None:
        self._classes: dict[str, type] = {}

    def decode(self, schema_name: str, schema_data: bytes, data: bytes):
        cls = self._classes.get(schema_name)
        if cls is None:
            fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
            pool = descriptor_pool.DescriptorPool()
            for fd in fds.file:
                pool.Add(fd)
            cls = self._classes[schema_name] = message_factory.GetMessageClass(
                pool.FindMessageTypeByName(schema_name))
        return cls.FromString(data)


def roundtrip(msg):
    """A foxglove-sdk message (opaque from Python) as the protobuf a reader of its bytes sees."""
    sch = type(msg).get_schema()
    return ProtoDecoder().decode(sch.name, sch.data, msg.encode())

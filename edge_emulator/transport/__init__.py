"""Transport layer: Zenoh sessions, key space, msgpack envelope, signed weight bundles."""

from . import keys
from .envelope import (
    ALLOWED_DTYPES,
    ENVELOPE_VERSION,
    SCHEMAS,
    Array,
    DictOf,
    ListOf,
    Opt,
    RejectCounter,
    WireError,
    decode,
    decode_array,
    encode,
    encode_array,
    is_finite,
    register_schema,
    safe_callback,
)
from .keys import DEFAULT_SYSTEM, KeySpace, SettingError, ParsedKey, device_index, parse_key, role_id
from .session import (
    DEFAULT_ROUTER_ENDPOINT,
    Endpoint,
    TransportError,
    ZenohConfig,
    build_config,
    free_port,
    open_session,
    parse_endpoint,
    run_router,
)
from .weights import (
    INSECURE_DEV_KEY,
    BundleRejected,
    device_party,
    load_key,
    pack_bundle,
    publish_bundle,
    state_digest,
    unpack_bundle,
)

__all__ = [
    "ALLOWED_DTYPES", "ENVELOPE_VERSION", "SCHEMAS", "Array", "DictOf", "ListOf", "Opt",
    "RejectCounter", "WireError", "decode", "decode_array", "encode", "encode_array", "is_finite",
    "register_schema", "safe_callback",
    "keys", "DEFAULT_SYSTEM", "KeySpace", "SettingError", "ParsedKey", "device_index", "parse_key", "role_id",
    "DEFAULT_ROUTER_ENDPOINT", "Endpoint", "TransportError", "ZenohConfig", "build_config",
    "free_port", "open_session", "parse_endpoint", "run_router",
    "INSECURE_DEV_KEY", "BundleRejected", "device_party", "load_key", "pack_bundle",
    "publish_bundle", "state_digest", "unpack_bundle",
]

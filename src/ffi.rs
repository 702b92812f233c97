//! C ABI. STUB.

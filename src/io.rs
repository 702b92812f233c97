//! Loading and writing frames and results. STUB.

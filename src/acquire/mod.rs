//! Real-time acquisition front end. STUB.

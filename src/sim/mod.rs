//! The synthetic microscope. STUB.

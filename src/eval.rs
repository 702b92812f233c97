//! Accuracy evaluation of a stack result against simulator ground truth. STUB.

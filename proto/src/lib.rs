//! `.proto` files and generated gRPC code (later; not yet implemented).

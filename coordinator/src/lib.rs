//! K-task scheduling and the job API (later; not yet implemented).

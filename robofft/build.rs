// The binary embeds CPython in its LIBERO worker processes. Without an rpath to the interpreter's own
// LIBDIR the dynamic loader silently picks the system libpython (Debian's 3.11.2 with its own stdlib).
fn main() {
    pyo3_build_config::add_libpython_rpath_link_args();
}

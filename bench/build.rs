// The LIBERO bench links the bridge, which embeds CPython: its unit-test binary needs the rpath to the
// interpreter's own LIBDIR as the `robofft` binary does, or the loader picks the system libpython.
fn main() {
    pyo3_build_config::add_libpython_rpath_link_args();
}

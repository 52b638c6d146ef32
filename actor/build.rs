//! Binaries and tests of this package find libtorch at run time without LD_LIBRARY_PATH: an rpath
//! to `$LIBTORCH/lib` (set by `.cargo/config.toml`, see `scripts/libtorch.sh`).
fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    if let Some(dir) = std::env::var_os("LIBTORCH") {
        let lib = std::path::Path::new(&dir).join("lib");
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    }
}

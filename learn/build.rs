//! Embeds the folder of the libtorch that torch-sys linked as an rpath, so this crate's tests
//! find libtorch without LD_LIBRARY_PATH (with the `torch` feature).
fn main() {
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
}

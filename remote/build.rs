//! Embeds the folder of the libtorch that torch-sys linked as an rpath, so the agent crate's
//! tests find libtorch without LD_LIBRARY_PATH; compiles the remote-training protocol
//! (proto/rtrl.proto) into Rust with protox, so no protoc is needed.
fn main() {
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
    println!("cargo:rerun-if-changed=proto/rtrl.proto");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let descriptors =
        protox::compile(["rtrl.proto"], ["proto"]).expect("proto/rtrl.proto compiles");
    prost_build::Config::new()
        .compile_fds(descriptors)
        .expect("the protocol's Rust code is generated");
}

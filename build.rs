//! Put the directory of the libpython that pyo3 links into the binaries' rpath.
//!
//! pyo3 passes `-L <libdir>` at link time but no rpath, so at run time the dynamic loader picks
//! whatever `libpython3.x.so` it finds first, here Debian's `/lib/x86_64-linux-gnu` copy with a
//! different `sys.prefix` and no access to the venv the project built against, and it does so
//! silently (measured; see python/README.md). With the rpath, the binary, the test
//! executables and the venv all agree on one interpreter.

fn main() {
    let config = pyo3_build_config::get();
    if let Some(dir) = config.lib_dir() {
        // `-arg` (not `-arg-bins`): the integration-test executables and unit-test binaries embed
        // Python too.
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    // The venv check in src/envs/python.rs compares against this before starting Python.
    let v = config.version();
    println!(
        "cargo:rustc-env=STORM_PYO3_PYTHON_VERSION={}.{}",
        v.major, v.minor
    );
    // `--features mkl`: vendor/intel-mkl-src found the MKL prefix (or stopped the build with a
    // message naming scripts/setup-mkl.sh). Its three static archives reference each other, so
    // they go to the final link in one group; its lib dir goes in the rpath for `libiomp5.so`,
    // so the binaries run without LD_LIBRARY_PATH.
    if std::env::var_os("CARGO_FEATURE_MKL").is_some() {
        let lib = std::env::var("DEP_MKL_CORE_LIB").expect("intel-mkl-src reports its lib dir");
        println!("cargo:rustc-link-arg=-Wl,--start-group");
        for a in ["mkl_intel_lp64", "mkl_intel_thread", "mkl_core"] {
            println!("cargo:rustc-link-arg={lib}/lib{a}.a");
        }
        println!("cargo:rustc-link-arg=-Wl,--end-group");
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
    println!("cargo:rerun-if-env-changed=PYO3_CONFIG_FILE");
}

//! Device selection: `cpu` or `cuda[:N]` (the latter needs the `cuda` cargo feature).

use candle_core::Device;

/// Parse a device name as the CLI's `--device` takes it.
pub fn parse_device(name: &str) -> candle_core::Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        s if s == "cuda" || s.starts_with("cuda:") => {
            let ordinal = match s.strip_prefix("cuda:") {
                Some(n) => n.parse::<usize>().map_err(|_| {
                    candle_core::Error::Msg(format!("bad device `{s}`: expected cuda:<index>"))
                })?,
                None => 0,
            };
            if !candle_core::utils::cuda_is_available() {
                return Err(candle_core::Error::Msg(format!(
                    "device `{s}` asked for, but this storm was built without CUDA; rebuild with \
                     `cargo build --release --features cuda`"
                )));
            }
            Device::new_cuda(ordinal)
        }
        other => Err(candle_core::Error::Msg(format!(
            "unknown device `{other}`: expected cpu, cuda or cuda:<index>"
        ))),
    }
}

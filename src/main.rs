fn main() -> std::process::ExitCode {
    dstcalib::cli::main()
}

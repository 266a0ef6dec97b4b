//! Kernel selection through `ROVERFLY_BF16_KERNEL` (its own test binary: the variable is
//! process-wide).

use roverfly_kernels::{Kernel, KERNEL_ENV};

#[test]
fn the_environment_variable_forces_a_kernel_and_bad_names_are_refused() {
    // This test binary has one test, so nothing reads the environment concurrently.
    std::env::remove_var(KERNEL_ENV);
    assert_eq!(Kernel::detect(), Ok(Kernel::best()));
    for k in Kernel::ALL {
        std::env::set_var(KERNEL_ENV, k.name());
        if k.available() {
            assert_eq!(Kernel::detect(), Ok(k), "{} forced", k.name());
        } else {
            let e = Kernel::detect().expect_err("an unavailable kernel is refused");
            assert!(e.contains(k.name()) && e.contains("cannot run"), "{e}");
        }
    }
    std::env::set_var(KERNEL_ENV, "gpu");
    let e = Kernel::detect().expect_err("unknown name");
    assert!(e.contains("\"gpu\"") && e.contains(KERNEL_ENV), "{e}");
    // The portable kernel runs everywhere.
    assert!(Kernel::Portable.available());
    std::env::remove_var(KERNEL_ENV);
}

//! The C ABI of Photon Force's PF32 library, as its public header `PF32_API.h` (with
//! `PF_types.h`) declares it, resolved at run time from a shared library with `libloading`.
//!
//! Types, from the headers: `PF32_HANDLE` is `void *`; the enums (`PF32_mode`,
//! `PF32_conn_status`) are C `int`s; `bool` is C99 `_Bool` (Rust's `bool` has the same ABI);
//! `unsigned int` is `u32` and `double` `f64`. Every function is `extern "C"` (the header wraps
//! them in `extern "C"`, no calling-convention macro besides the export attribute).
//!
//! This is one of the two modules allowed `unsafe` (the other is the simulated library's
//! exported ABI, `pf32-sim`): each call passes a handle obtained from `PF32_construct` and
//! buffers sized from what the library itself reports (`getEnabledHeight`, the footer flag).
#![allow(unsafe_code)] // reason: calling a C library through function pointers it exports

use std::ffi::{c_char, c_int, c_uint, c_void};

use libloading::Library;

/// `PF32_HANDLE`.
pub type Handle = *mut c_void;

/// `PF32_conn_status` values (`PF_types.h`).
pub mod status {
    /// No camera connected.
    pub const DISCONNECTED: i32 = 0;
    /// Camera connected, firmware not yet loaded.
    pub const CONNECTED_PRE_INIT: i32 = 1;
    /// Connected, initialised, ready.
    pub const READY: i32 = 2;
    /// Cannot continue without human intervention (see the vendor's log).
    pub const ERROR: i32 = 3;
}

/// `PF32_mode` values (`PF_types.h`).
pub mod mode {
    /// Photon counting.
    pub const PHOTON_COUNTING: i32 = 0;
    /// TCSPC, the laser's SYNC as TDC stop.
    pub const TCSPC_LASER_MASTER: i32 = 1;
}

/// `MAX_SERIAL_NUMBER_LENGTH` / `MAX_MODEL_NUMBER_LENGTH` (`PF_types.h`): the string buffers
/// need one byte more.
pub const MAX_STRING_LENGTH: usize = 32;

/// The functions the driver uses, by their names in `PF32_API.h`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Api {
    pub construct: unsafe extern "C" fn() -> Handle,
    pub destruct: unsafe extern "C" fn(Handle),
    pub get_link_status: unsafe extern "C" fn(Handle) -> c_int,
    pub get_width: unsafe extern "C" fn(Handle) -> c_uint,
    pub get_height: unsafe extern "C" fn(Handle) -> c_uint,
    pub get_enabled_height: unsafe extern "C" fn(Handle) -> c_uint,
    pub get_bit_mode: unsafe extern "C" fn(Handle) -> c_uint,
    pub set_mode: unsafe extern "C" fn(Handle, c_int),
    pub set_exposure_us: unsafe extern "C" fn(Handle, f64),
    pub get_exposure_us: unsafe extern "C" fn(Handle) -> f64,
    pub set_regions_of_interest: unsafe extern "C" fn(Handle, *const bool, *const bool),
    pub set_enable_positional_data: unsafe extern "C" fn(Handle, bool),
    pub get_enable_positional_data: unsafe extern "C" fn(Handle) -> bool,
    pub purge_bulk_frame_buffer: unsafe extern "C" fn(Handle),
    pub get_next_frames_short: unsafe extern "C" fn(Handle, *mut u16, c_uint, bool, bool) -> bool,
    pub get_serial_number: unsafe extern "C" fn(Handle, *mut c_char),
}

/// Every symbol [`Api`] resolves, in the order it tries them.
pub const SYMBOLS: [&str; 16] = [
    "PF32_construct",
    "PF32_destruct",
    "getLinkStatus",
    "getWidth",
    "getHeight",
    "getEnabledHeight",
    "getBitMode",
    "setMode",
    "setExposure_us",
    "getExposure_us",
    "setRegionsOfInterest",
    "setEnablePositionalData",
    "getEnablePositionalData",
    "purgeBulkFrameBuffer",
    "getNextFrames_short",
    "getSerialNumber",
];

/// Why a library could not be used.
#[derive(Debug)]
pub(crate) enum LoadError {
    /// The loader could not open the file (its message).
    Open(String),
    /// A symbol is missing (the symbol, the loader's message).
    Symbol(&'static str, String),
}

/// Opens the library at `path` (a file name alone is searched on the loader path) and resolves
/// every function of [`Api`].
pub(crate) fn load(path: &str) -> Result<(Library, Api), LoadError> {
    // SAFETY: opening a library runs its initialisers; the library named in rig.toml is the
    // vendor's (or the simulated one), whose initialisers the operator chose to run.
    let lib = unsafe { Library::new(path) }.map_err(|e| LoadError::Open(e.to_string()))?;
    macro_rules! sym {
        ($name:literal) => {{
            // SAFETY: the symbol's type is the one PF32_API.h declares for this name.
            let s = unsafe { lib.get($name.as_bytes()) }
                .map_err(|e| LoadError::Symbol($name, e.to_string()))?;
            *s
        }};
    }
    let api = Api {
        construct: sym!("PF32_construct"),
        destruct: sym!("PF32_destruct"),
        get_link_status: sym!("getLinkStatus"),
        get_width: sym!("getWidth"),
        get_height: sym!("getHeight"),
        get_enabled_height: sym!("getEnabledHeight"),
        get_bit_mode: sym!("getBitMode"),
        set_mode: sym!("setMode"),
        set_exposure_us: sym!("setExposure_us"),
        get_exposure_us: sym!("getExposure_us"),
        set_regions_of_interest: sym!("setRegionsOfInterest"),
        set_enable_positional_data: sym!("setEnablePositionalData"),
        get_enable_positional_data: sym!("getEnablePositionalData"),
        purge_bulk_frame_buffer: sym!("purgeBulkFrameBuffer"),
        get_next_frames_short: sym!("getNextFrames_short"),
        get_serial_number: sym!("getSerialNumber"),
    };
    Ok((lib, api))
}

/// A constructed PF32 object: the handle with the library that made it, destroyed on drop
/// (`PF32_destruct`) before the library is unloaded.
pub(crate) struct Camera {
    api: Api,
    handle: Handle,
    // Declared last: dropped after `Drop::drop` has called PF32_destruct.
    _lib: Library,
}

// SAFETY: the handle is only used through `&mut self` (one thread at a time); the vendor's
// object is not tied to the thread that created it (pando moves it between threads too).
unsafe impl Send for Camera {}

impl Camera {
    /// `PF32_construct`; `None` when it returns a null handle.
    pub fn construct(lib: Library, api: Api) -> Option<Camera> {
        // SAFETY: PF32_construct takes no argument and returns a handle or null.
        let handle = unsafe { (api.construct)() };
        (!handle.is_null()).then_some(Camera {
            api,
            handle,
            _lib: lib,
        })
    }

    pub fn link_status(&mut self) -> i32 {
        // SAFETY: a live handle (see the type's doc); likewise below.
        unsafe { (self.api.get_link_status)(self.handle) }
    }
    pub fn width(&mut self) -> u32 {
        unsafe { (self.api.get_width)(self.handle) }
    }
    pub fn height(&mut self) -> u32 {
        unsafe { (self.api.get_height)(self.handle) }
    }
    pub fn enabled_height(&mut self) -> u32 {
        unsafe { (self.api.get_enabled_height)(self.handle) }
    }
    pub fn bit_mode(&mut self) -> u32 {
        unsafe { (self.api.get_bit_mode)(self.handle) }
    }
    pub fn set_mode(&mut self, mode: i32) {
        unsafe { (self.api.set_mode)(self.handle, mode) }
    }
    pub fn set_exposure_us(&mut self, us: f64) {
        unsafe { (self.api.set_exposure_us)(self.handle, us) }
    }
    pub fn exposure_us(&mut self) -> f64 {
        unsafe { (self.api.get_exposure_us)(self.handle) }
    }
    pub fn set_regions_of_interest(&mut self, columns: &[bool; 32], rows: &[bool; 32]) {
        // SAFETY: the header asks for arrays of 32 bools each.
        unsafe { (self.api.set_regions_of_interest)(self.handle, columns.as_ptr(), rows.as_ptr()) }
    }
    pub fn set_enable_positional_data(&mut self, on: bool) {
        unsafe { (self.api.set_enable_positional_data)(self.handle, on) }
    }
    pub fn positional_data(&mut self) -> bool {
        unsafe { (self.api.get_enable_positional_data)(self.handle) }
    }
    pub fn purge(&mut self) {
        unsafe { (self.api.purge_bulk_frame_buffer)(self.handle) }
    }

    /// `getNextFrames_short` into `buf`, `frames` frames of `words_per_frame` each.
    ///
    /// # Panics
    /// If `buf` is shorter than `frames * words_per_frame`.
    pub fn next_frames_short(
        &mut self,
        buf: &mut [u16],
        frames: u32,
        words_per_frame: usize,
        purge_first: bool,
    ) -> bool {
        assert!(buf.len() >= frames as usize * words_per_frame);
        // SAFETY: the buffer holds `frames` frames of the size the library reported (enabled
        // height x width, plus the footer when positional data are on).
        unsafe {
            (self.api.get_next_frames_short)(
                self.handle,
                buf.as_mut_ptr(),
                frames,
                true,
                purge_first,
            )
        }
    }

    pub fn serial_number(&mut self) -> String {
        let mut buf = [0 as c_char; MAX_STRING_LENGTH + 1];
        // SAFETY: the header asks for MAX_SERIAL_NUMBER_LENGTH + 1 bytes.
        unsafe { (self.api.get_serial_number)(self.handle, buf.as_mut_ptr()) };
        let bytes: Vec<u8> = buf
            .iter()
            .take_while(|&&c| c != 0)
            .map(|&c| c as u8)
            .collect();
        String::from_utf8_lossy(&bytes).into_owned()
    }
}

impl Drop for Camera {
    fn drop(&mut self) {
        // SAFETY: the handle came from PF32_construct and is destroyed exactly once.
        unsafe { (self.api.destruct)(self.handle) }
    }
}

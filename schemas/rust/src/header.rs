//! Uniform access to the `header` field every top-level message carries.

use crate::v1;

/// A message whose first field is a `tether.v1.Header`.
pub trait HasHeader {
    fn header_mut(&mut self) -> &mut v1::Header;
    fn header(&self) -> Option<&v1::Header>;
}

macro_rules! has_header {
    ($($t:ident),* $(,)?) => {$(
        impl HasHeader for v1::$t {
            fn header_mut(&mut self) -> &mut v1::Header {
                self.header.get_or_insert_with(Default::default)
            }
            fn header(&self) -> Option<&v1::Header> {
                self.header.as_ref()
            }
        }
    )*};
}

has_header!(
    Error, EmbodimentDescription, JointState, JointCommand, Image, InferenceRequest, ActionChunk,
    VlmEncodeRequest, VlmFeatures, SmootherStatus, ResetRequest, EpisodeStatus,
);

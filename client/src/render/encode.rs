//! PNG output: [`encode_png`] writes an [`Image`] as an 8-bit palette PNG (with the `png`
//! crate).

use std::io::{self, Write};

use super::Image;

/// Writes `image` as a PNG (8-bit palette colour, no interlace) to `out`.
///
/// # Errors
/// Any error `out` returns; [`io::ErrorKind::InvalidInput`] if the image's pixel count is
/// not `width * height`, a side is 0, or the palette is empty or over 256 colours.
pub fn encode_png(image: &Image, out: impl Write) -> io::Result<()> {
    let (w, h) = (image.width as usize, image.height as usize);
    if w == 0 || h == 0 || image.pixels.len() != w * h {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!(
                "image: {} pixels for {} x {}",
                image.pixels.len(),
                image.width,
                image.height
            ),
        ));
    }
    if image.palette.is_empty() || image.palette.len() > 256 {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("image.palette: {} colours (1 to 256)", image.palette.len()),
        ));
    }
    let palette: Vec<u8> = image.palette.iter().flatten().copied().collect();
    let mut encoder = png::Encoder::new(out, image.width, image.height);
    encoder.set_color(png::ColorType::Indexed);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_palette(palette);
    // Maps are mostly long runs of one colour, which the fast deflate packs well; row
    // filters do nothing useful for palette indices.
    encoder.set_compression(png::Compression::Fast);
    encoder.set_filter(png::Filter::NoFilter);
    let mut writer = encoder.write_header().map_err(io_error)?;
    writer.write_image_data(&image.pixels).map_err(io_error)?;
    writer.finish().map_err(io_error)
}

/// The I/O error itself, or `InvalidInput` for what the encoder refused.
fn io_error(e: png::EncodingError) -> io::Error {
    match e {
        png::EncodingError::IoError(e) => e,
        other => io::Error::new(io::ErrorKind::InvalidInput, other),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::render::view::tests::leaf;
    use crate::render::{render_top_view, FreeSpace, RenderOptions};

    /// Decodes a PNG with the `png` crate, palette expanded: (width, height, RGB bytes).
    fn decode_png(bytes: &[u8]) -> (u32, u32, Vec<u8>) {
        let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
        decoder.set_transformations(png::Transformations::EXPAND);
        let mut reader = decoder.read_info().unwrap();
        let info = reader.info();
        assert_eq!(info.color_type, png::ColorType::Indexed);
        assert_eq!(info.bit_depth, png::BitDepth::Eight);
        let mut rgb = vec![0; reader.output_buffer_size().unwrap()];
        let frame = reader.next_frame(&mut rgb).unwrap();
        assert_eq!(frame.color_type, png::ColorType::Rgb);
        rgb.truncate(frame.buffer_size());
        (frame.width, frame.height, rgb)
    }

    #[test]
    fn png_round_trips_pixels_and_dimensions() {
        let bounds = ([0.0, 0.0, 0.0], [37.0, 23.0, 5.0]);
        let mut leaves = Vec::new();
        for i in 0..37 {
            for j in 0..23 {
                if (i * 7 + j * 3) % 5 != 0 {
                    let z = f64::from((i + j) % 6);
                    leaves.push(leaf([f64::from(i), f64::from(j), z], 1.0, (i + j) % 3 != 0));
                }
            }
        }
        let options = RenderOptions {
            pixel_m: Some(1.0),
            free_space: FreeSpace::Shown,
            ..RenderOptions::default()
        };
        let image = render_top_view(&leaves, bounds, &options);
        let mut png = Vec::new();
        encode_png(&image, &mut png).unwrap();
        let (w, h, rgb) = decode_png(&png);
        assert_eq!((w, h), (37, 23));
        assert_eq!(rgb, image.to_rgb());

        // Long runs (a mostly empty map) compress to little.
        let blank = render_top_view(
            &[],
            ([0.0; 3], [1000.0, 1000.0, 1.0]),
            &RenderOptions {
                pixel_m: Some(1.0),
                ..RenderOptions::default()
            },
        );
        let mut png = Vec::new();
        encode_png(&blank, &mut png).unwrap();
        assert!(png.len() < 20_000, "{} bytes", png.len());
        let (w, h, rgb) = decode_png(&png);
        assert_eq!((w, h), (1000, 1000));
        assert!(rgb.iter().all(|&b| b == 255));
    }

    #[test]
    fn png_rejects_inconsistent_images() {
        let mut image = render_top_view(&[], ([0.0; 3], [2.0; 3]), &RenderOptions::default());
        image.pixels.pop();
        assert_eq!(
            encode_png(&image, Vec::new()).unwrap_err().kind(),
            io::ErrorKind::InvalidInput
        );
    }
}

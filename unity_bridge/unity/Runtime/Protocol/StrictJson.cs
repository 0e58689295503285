using System;
using System.Globalization;
using System.IO;
using System.Text;
using System.Text.RegularExpressions;
using Newtonsoft.Json;
using Newtonsoft.Json.Linq;

namespace Comanip.Headset.Protocol
{
    /// <summary>
    /// Parses one JSON document the way Python's json module reads the wire: strict UTF-8,
    /// double-quoted strings and names, no comments, nothing after the document. Newtonsoft
    /// alone is lenient (single quotes, bare names, comments, ISO strings turned into dates,
    /// octal and hex numbers); a frame the server would reject must not be accepted here, so
    /// tokens are checked one by one.
    /// <para>
    /// Numbers get Python's reasons: an integer outside int64 is integer_out_of_range, a literal
    /// that overflows a double (<c>1e400</c>) is non_finite, and the bare words NaN/Infinity are
    /// malformed (they are not JSON). Newtonsoft reports such numbers differently from version to
    /// version (a BigInteger, infinity, or an exception worded its own way), so the bare words and
    /// numbers are read from the text first (<see cref="ScanBareWords"/>); a refused number is
    /// replaced by 0 for Newtonsoft and refused when the reader reaches it, so a syntax error
    /// before it still comes first, as in Python.
    /// </para>
    /// </summary>
    public static class StrictJson
    {
        private static readonly UTF8Encoding Utf8 = new UTF8Encoding(false, true);

        /// <summary>Parse UTF-8 bytes; throws ProtocolException(malformed) saying what is wrong.</summary>
        public static JToken Parse(byte[] data)
        {
            string text;
            try
            {
                text = Utf8.GetString(data);
            }
            catch (ArgumentException exc)
            {
                throw new ProtocolException(RejectReasons.Malformed, "not UTF-8: " + exc.Message);
            }
            return Parse(text);
        }

        public static JToken Parse(string text)
        {
            var refused = ScanBareWords(ref text);
            var reader = new JsonTextReader(new StringReader(text))
            {
                DateParseHandling = DateParseHandling.None,
                FloatParseHandling = FloatParseHandling.Double,
            };
            try
            {
                if (!reader.Read())
                    throw Bad("empty document");
                JToken root = ReadValue(reader, refused);
                if (reader.Read())
                    throw Bad("unexpected " + reader.TokenType + " after the document");
                if (refused.Refusal != null)
                    throw refused.Refusal; // not reached as a number token: cannot happen for text the reader accepts; never accept it
                return root;
            }
            catch (JsonException exc)
            {
                throw Bad(exc.Message);
            }
        }

        private static ProtocolException Bad(string what)
        {
            return new ProtocolException(RejectReasons.Malformed, "not JSON: " + what);
        }

        /// <summary>The first number the text holds that Python refuses by range, and how many numbers come before it.</summary>
        private sealed class RefusedNumber
        {
            public ProtocolException Refusal;
            public int Ordinal = -1;
            public int NumbersRead;
        }

        /// <summary>A JSON number (RFC 8259) at the start of a bare word, as Python's json scanner matches it.</summary>
        private static readonly Regex NumberPrefix = new Regex(@"\G-?(0|[1-9][0-9]*)(\.[0-9]+)?([eE][-+]?[0-9]+)?", RegexOptions.CultureInvariant);

        private static bool IsWordChar(char c)
        {
            return (c >= '0' && c <= '9') || (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || c == '.' || c == '+' || c == '-' || c == '_';
        }

        /// <summary>
        /// Read every bare word outside strings, in document order: true, false, null and numbers
        /// pass; the first other word (NaN, Infinity, a bare name, <c>01</c>, <c>0x10</c>, <c>.5</c>)
        /// throws malformed, unless a number Python refuses by range comes first. That number is
        /// replaced by 0 in <paramref name="text"/> and returned with its ordinal among the numbers.
        /// </summary>
        private static RefusedNumber ScanBareWords(ref string text)
        {
            var refused = new RefusedNumber();
            int numbers = 0;
            bool inString = false;
            for (int i = 0; i < text.Length; i++)
            {
                char c = text[i];
                if (inString)
                {
                    if (c == '\\')
                        i++;
                    else if (c == '"')
                        inString = false;
                    continue;
                }
                if (c == '"')
                {
                    inString = true;
                    continue;
                }
                if (!IsWordChar(c))
                    continue;
                int end = i;
                while (end < text.Length && IsWordChar(text[end]))
                    end++;
                string word = text.Substring(i, end - i);
                Match number = NumberPrefix.Match(text, i);
                if (number.Success && number.Length > 0)
                {
                    // Python converts the number it matched before looking at what follows it.
                    ProtocolException refusal = RangeRefusal(number.Value);
                    if (refusal != null)
                    {
                        refused.Refusal = refusal;
                        refused.Ordinal = numbers;
                        text = text.Substring(0, i) + "0" + text.Substring(end);
                        return refused;
                    }
                }
                if (number.Success && number.Length == word.Length)
                    numbers++;
                else if (word != "true" && word != "false" && word != "null")
                    throw Bad(word.Length > 32 ? word.Substring(0, 32) + "..." : word);
                i = end - 1;
            }
            return refused;
        }

        /// <summary>The reason Python gives a number literal it cannot hold, or null if it is in range.</summary>
        private static ProtocolException RangeRefusal(string literal)
        {
            string shown = literal.Length > 32 ? literal.Substring(0, 32) + "..." : literal;
            if (literal.IndexOfAny(new[] { '.', 'e', 'E' }) < 0)
            {
                long ignored;
                if (long.TryParse(literal, NumberStyles.AllowLeadingSign, CultureInfo.InvariantCulture, out ignored))
                    return null;
                return new ProtocolException(RejectReasons.IntegerOutOfRange,
                    "integer of " + literal.TrimStart('-').Length + " digits is outside int64: " + shown);
            }
            double value;
            if (double.TryParse(literal, NumberStyles.Float, CultureInfo.InvariantCulture, out value) && !double.IsInfinity(value))
                return null;
            return new ProtocolException(RejectReasons.NonFinite, "number " + shown + " is not finite as a double");
        }

        private static void CountNumber(RefusedNumber refused)
        {
            if (refused.NumbersRead == refused.Ordinal)
                throw refused.Refusal;
            refused.NumbersRead++;
        }

        private static JToken ReadValue(JsonTextReader reader, RefusedNumber refused)
        {
            switch (reader.TokenType)
            {
                case JsonToken.StartObject:
                    var obj = new JObject();
                    while (true)
                    {
                        if (!reader.Read())
                            throw Bad("unterminated object");
                        if (reader.TokenType == JsonToken.EndObject)
                            return obj;
                        if (reader.TokenType != JsonToken.PropertyName)
                            throw Bad("expected a property name, got " + reader.TokenType);
                        if (reader.QuoteChar != '"')
                            throw Bad("property names must be double-quoted (at " + reader.Path + ")");
                        string name = (string)reader.Value;
                        if (!reader.Read())
                            throw Bad("unterminated object");
                        obj[name] = ReadValue(reader, refused); // a repeated name keeps the last value, as in Python
                    }
                case JsonToken.StartArray:
                    var arr = new JArray();
                    while (true)
                    {
                        if (!reader.Read())
                            throw Bad("unterminated array");
                        if (reader.TokenType == JsonToken.EndArray)
                            return arr;
                        arr.Add(ReadValue(reader, refused));
                    }
                case JsonToken.String:
                    if (reader.QuoteChar != '"')
                        throw Bad("strings must be double-quoted (at " + reader.Path + ")");
                    return new JValue((string)reader.Value);
                case JsonToken.Integer:
                    CountNumber(refused);
                    if (!(reader.Value is long))
                        throw new ProtocolException(RejectReasons.IntegerOutOfRange, "integer outside int64 (at " + reader.Path + ")");
                    return new JValue((long)reader.Value);
                case JsonToken.Float:
                    CountNumber(refused);
                    double d = Convert.ToDouble(reader.Value, CultureInfo.InvariantCulture);
                    if (double.IsNaN(d) || double.IsInfinity(d))
                        throw new ProtocolException(RejectReasons.NonFinite, "number not finite as a double (at " + reader.Path + ")");
                    return new JValue(d);
                case JsonToken.Boolean:
                    return new JValue((bool)reader.Value);
                case JsonToken.Null:
                    return JValue.CreateNull();
                default:
                    throw Bad("unsupported token " + reader.TokenType + " (at " + reader.Path + ")");
            }
        }
    }
}
